"""The live screen: a rich :class:`~rich.layout.Layout` drawn from a :class:`SessionView`.

::

    header   study · participant · day · device and its state
    ┌ now ─────────────────────┐┌ live · last stride ──────┐
    │ step, what comes next     ││ tracking error, torque,  │
    │ step / day / study bars   ││ stiffness in use         │
    ├ timeline ────────────────┤├ optimiser ──────────────┤
    │ done ✓, current ▶, next › ││ generation g of G, σ,    │
    │ and the rest, with times  ││ mean, best, this gen's   │
    └───────────────────────────┘│ trials and their costs   │
    ┌ operator ────────────────────────────────────────────┐
    │ the prompt, the trial under review, pause, stop       │
    ┌ warnings ────────────────────────────────────────────┐
    keys: what each key does now
"""

from __future__ import annotations

from collections.abc import Iterable

from rich.console import Console, ConsoleOptions, Group, RenderableType, RenderResult
from rich.layout import Layout
from rich.panel import Panel
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table
from rich.text import Text

from hilo_protocol.console.state import CandidateRow, SessionView, TimelineRow, hms, k_text
from hilo_protocol.core_types import LEGS
from hilo_protocol.day_plan import Step

_MARK = {"done": ("✓", "green"), "current": ("▶", "bold yellow"), "next": ("›", "cyan"),
         "pending": ("·", "dim")}


#: The device's state in fewer words, for a narrow header.
_SHORT_STATUS = {"transparent (no assistance)": "transparent", "unloaded (break)": "break",
                 "safe state (paused)": "paused (safe)"}


def header_variants(view: SessionView) -> list[Text]:
    """The header line, from the fullest to the most compact.

    The study, participant, day, the feedback page's address and the device's state are
    in every variant; the labels, the driver, ``realtime``, the badge and the device's
    name go first, in that order, when the terminal is narrow. The state comes last, so
    nothing else moves when it changes.
    """
    app = view.app
    status = view.device_status()
    style = {"assisting": "bold green", "waiting": "yellow"}.get(status, "bold cyan")
    if status.startswith("safe state"):
        style = "bold red"
    url = view.feedback_url

    def line(labels: bool, driver: bool, realtime: bool, badge: bool, device: bool,
             short: bool) -> Text:
        sep = ("  ", "") if labels else (" · ", "dim")
        text = Text()
        if badge:
            text.append(" HILO ", "bold white on blue")
            text.append(" ")
        parts: list[tuple[str, str]] = [
            ("study ", app.protocol.name), ("participant ", app.participant.id),
            ("day ", f"{app.day} of {app.protocol.days}" if labels else
             f"day {app.day}/{app.protocol.days}")]
        if device:
            parts.append(("device ", f"{app.device.name} ({app.device.driver})" if driver
                          else app.device.name))
        if url:
            parts.append(("page ", url))
        for i, (label, value) in enumerate(parts):
            if i:
                text.append(*sep)
            if labels:
                text.append(label, "dim")
            text.append(value, "bold")
        if realtime and app.realtime:
            text.append(*sep)
            text.append("realtime", "dim")
        text.append(*sep)
        text.append((_SHORT_STATUS.get(status, status) if short else status).upper(), style)
        text.no_wrap, text.overflow = True, "ellipsis"
        return text

    return [line(True, True, True, True, True, False),
            line(True, False, False, True, True, False),
            line(False, False, False, True, True, False),
            line(False, False, False, False, True, True),
            line(False, False, False, False, False, True)]


class Header:
    """The header: the fullest variant of :func:`header_variants` that fits the width."""

    def __init__(self, view: SessionView) -> None:
        self.variants = header_variants(view)

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        """The first variant no wider than the line (the last, cut, if none is)."""
        yield next((t for t in self.variants if t.cell_len <= options.max_width),
                   self.variants[-1])


def header(view: SessionView) -> Header:
    """One line: study, participant, day, device, the feedback page, the device's state."""
    return Header(view)


def _bars(view: SessionView) -> Progress:
    """Step, day and study as progress bars with the time left (rich Progress, not started)."""
    bars = Progress(TextColumn("{task.description:<5}"), BarColumn(bar_width=None),
                    TextColumn("{task.fields[left]}"), expand=True, auto_refresh=False)
    # rich's add_task takes a float ``completed`` (its annotation says int): the ignores
    timing = view.step_time()
    if timing is not None:
        elapsed, planned = timing
        bars.add_task("step", total=planned or 1, completed=elapsed,  # type: ignore[arg-type]
                      left=f"{hms(planned - elapsed)} left of {hms(planned)}")
    else:
        bars.add_task("step", total=1, completed=0, left="not started")
    day_total = view.plan.duration_s or 1.0
    day_left = view.day_left_s()
    bars.add_task("day", total=day_total, completed=day_total - day_left,  # type: ignore[arg-type]
                  left=f"{hms(day_left)} left of {hms(day_total)}")
    study_left, study_total = view.study_left_s(), view.study_s or 1.0
    bars.add_task("study", total=study_total, completed=study_total - study_left,  # type: ignore[arg-type]
                  left=f"{hms(study_left)} left of {hms(study_total)}")
    return bars


def _describe(step: Step | None) -> str:
    """``d1/bout2/trial5 · gen 2 · 0:20``: the id, what the id does not say, the length."""
    if step is None:
        return "-"
    parts = [step.id]
    if step.condition is not None and str(step.condition) not in step.id:
        parts.append(str(step.condition))
    if step.generation is not None:
        parts.append(f"gen {step.generation}")
    parts.append(hms(step.duration_s))
    return " · ".join(parts)


def now_panel(view: SessionView) -> Panel:
    """The current step, what comes next and the countdowns."""
    current, upcoming = view.current(), view.upcoming()
    if view.finished is not None:
        line = Text(view.finished, style="bold")
    elif current is None:
        line = Text("nothing left today", style="bold")
    else:
        state = "running" if view.running is not None else (
            "paused before" if view.paused else "next")
        line = Text.assemble((f"{state}: ", "dim"))
        if view.running is not None and view.attempt > 1 and current.is_trial:
            line.append(f"attempt {view.attempt} ", "bold magenta")
        line.append(_describe(current), "bold yellow")
    then = Text.assemble(("then: ", "dim"), _describe(upcoming) if upcoming else "end of day")
    for t in (line, then):
        t.no_wrap, t.overflow = True, "ellipsis"
    return Panel(Group(line, then, _bars(view)), title="now", title_align="left")


class TimelineView:
    """The day's timeline, windowed to the height it is given around the current row."""

    def __init__(self, rows: list[TimelineRow]) -> None:
        self.rows = rows

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        """A table of as many rows as fit, keeping the current one in view."""
        rows = self.rows
        height = options.height or len(rows)
        fit = max(1, height - 1)  # one line for the table header
        start = 0
        if len(rows) > fit:
            focus = next((i for i, r in enumerate(rows) if r.status in ("current", "next")),
                         len(rows) - 1)
            start = min(max(0, focus - 2), len(rows) - fit)
            fit -= 1  # one line says what is hidden
        shown = rows[start:start + fit]
        table = Table(expand=True, box=None, padding=(0, 1), show_edge=False)
        table.add_column("", width=1, no_wrap=True)
        table.add_column("step", ratio=1, no_wrap=True, overflow="ellipsis")
        table.add_column("done", justify="right", no_wrap=True, min_width=5)
        table.add_column("time", justify="right", no_wrap=True, min_width=7)
        for row in shown:
            mark, style = _MARK[row.status]
            count = f"{row.done}/{len(row.steps)}" if len(row.steps) > 1 else (
                "✓" if row.done else "")
            table.add_row(mark, row.label, count, hms(row.duration_s),
                          style=style if row.status != "pending" else "dim")
        yield table
        hidden_before, hidden_after = start, len(rows) - start - len(shown)
        hidden = [f"{n} {where}" for n, where in ((hidden_before, "above"),
                                                  (hidden_after, "below")) if n]
        if hidden:
            yield Text(f"  … {', '.join(hidden)}", style="dim")


def timeline_panel(view: SessionView) -> Panel:
    """The timeline in a panel."""
    rows = view.timeline()
    done = sum(r.status == "done" for r in rows)
    return Panel(TimelineView(rows), title=f"timeline · {done}/{len(rows)} done",
                 title_align="left")


def _pair(values: list[float] | None, fmt: str) -> tuple[str, str]:
    if values is None:
        return "-", "-"
    return fmt.format(values[0]), fmt.format(values[1])


def live_panel(view: SessionView) -> Panel:
    """Tracking error and assistance torque (RMS over the last stride), stiffness in use."""
    fig = view.live()
    table = Table(expand=True, box=None, padding=(0, 1), show_edge=False)
    table.add_column(f"trained leg ({view.app.participant.trained_leg})", no_wrap=True)
    table.add_column("hip", justify="right", no_wrap=True, min_width=5)
    table.add_column("knee", justify="right", no_wrap=True, min_width=5)
    table.add_row("tracking error RMS °", *_pair(fig.error_deg, "{:.2f}"))
    table.add_row("torque RMS Nm", *_pair(fig.torque_nm, "{:.1f}"))
    k = None
    if fig.stiffness is not None:
        trained = LEGS.index(str(view.app.participant.trained_leg))
        k = list(fig.stiffness[trained])
    table.add_row("stiffness Nm/rad", *_pair(k, "{:.0f}"), style="bold")
    running = view.running is not None and view.running.is_trial
    if fig.samples and not running:
        table.style = "dim"
    title = f"live · {fig.window}" if running or not fig.samples else \
        f"last trial · {fig.window}"
    return Panel(table, title=title, title_align="left")


def optimiser_panel(view: SessionView) -> Panel:
    """Generation g of G, σ, mean, best so far, and this generation's trials."""
    opt = view.optimiser()
    if opt.generation is not None:
        gen = Text.assemble(("generation ", "dim"), (f"{opt.generation} of {opt.generations}",
                                                     "bold"))
    elif opt.next_generation is not None:  # nothing sampled yet today
        gen = Text.assemble(("generation ", "dim"),
                            (f"{opt.next_generation} of {opt.generations}", "bold"),
                            (" next", "dim"))
    else:
        gen = Text.assemble(("generations ", "dim"), (str(opt.generations), "bold"))
    lines: list[RenderableType] = [
        Text.assemble(gen, ("   σ ", "dim"), (f"{opt.sigma:.1f}", "bold")),
        Text.assemble(("mean ", "dim"), k_text(opt.mean)),
        *([Text.assemble(("recommended ", "dim"), (k_text(opt.recommended), "bold cyan"),
                         *(() if "predicted_cost" not in opt.status else (
                             ("  predicted ", "dim"),
                             (f"{opt.status['predicted_cost']:.4f}", "cyan"))))]
          if opt.recommended is not None else []),
        Text.assemble(("best ", "dim"), ("-" if opt.best is None else
                                         f"{k_text(opt.best['stiffness'])}  "
                                         f"cost {opt.best['cost']:.4f}"), style="green")]
    return Panel(OptimiserBody(lines, opt.candidates), title=f"optimiser · {opt.name}",
                 title_align="left")


#: Column widths of the candidates' table: values never shift as they change.
_CANDIDATE_COLUMNS = (("trial", 5), ("K hip", 6), ("K knee", 6), ("cost", 8))


class OptimiserBody:
    """The optimiser's figures, then as many of this generation's trials as fit.

    When they do not all fit, the running (or next) trial stays in view and a last line
    says how many are hidden above and below.
    """

    def __init__(self, lines: list[RenderableType], candidates: list[CandidateRow]) -> None:
        self.lines = lines
        self.candidates = candidates

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        """The figures, the table window and its "more" marker."""
        yield from self.lines
        rows = self.candidates
        if not rows:
            return
        height = options.height if options.height is not None else len(rows) + 1
        fit = max(0, height - len(self.lines) - 1)  # one line for the table header
        start = 0
        if len(rows) > fit:
            fit = max(0, fit - 1)  # one line says what is hidden
            focus = next((i for i, c in enumerate(rows) if c.status == "running"),
                         next((i for i, c in enumerate(rows) if c.status == "pending"),
                              len(rows) - 1))
            start = min(max(0, focus - 1), max(0, len(rows) - fit))
        shown = rows[start:start + fit]
        table = Table(expand=True, box=None, padding=(0, 1), show_edge=False)
        for name, width in _CANDIDATE_COLUMNS:
            table.add_column(name, justify="right", no_wrap=True, min_width=width)
        best = min((c.cost for c in rows if c.cost is not None), default=None)
        for c in shown:
            cost = "running…" if c.status == "running" else (
                "" if c.cost is None else f"{c.cost:.4f}")
            style = "bold yellow" if c.status == "running" else (
                "green" if c.cost is not None and c.cost == best else
                "dim" if c.status == "pending" else "")
            table.add_row(str(c.number), f"{c.applied[0]:.0f}", f"{c.applied[1]:.0f}", cost,
                          style=style)
        if fit > 0:
            yield table
        above, below = start, len(rows) - start - len(shown)
        if above or below:
            hidden = [f"{n} {where}" for n, where in ((above, "above"), (below, "below")) if n]
            yield Text(f"  … {', '.join(hidden)} (of {len(rows)} trials)", style="dim",
                       no_wrap=True, overflow="ellipsis")


def operator_panel(view: SessionView) -> Panel:
    """What the operator is asked for now, or the session's state."""
    if view.review is not None:
        e = view.review
        left = view.review_left_s()
        text = Text.assemble(
            # the countdown first after the step: on the first line even at 80 columns
            ("REVIEW ", "bold black on yellow"), f" {e['step']} finished",
            (f" · accepted in {hms(left)}", "bold"), f" · cost {e['cost']['total']:.4f} · ",
            ("a", "bold"), " accept · ", ("r", "bold"), " reject (re-run, same candidate)")
        style = "yellow"
    elif view.prompt is not None:
        text = Text.assemble(("WAITING ", "bold black on yellow"), " ", (view.prompt, "bold"))
        style = "yellow"
    elif view.stop_requested and view.finished is None:
        text, style = Text("stopping safely: device to safe state …", style="bold red"), "red"
    elif view.paused:
        text = Text.assemble(("PAUSED ", "bold white on red"),
                             " device in safe state — press p to resume")
        style = "red"
    elif view.pause_requested:
        text = Text("pause requested: the device goes to safe state when this trial ends",
                    style="bold")
        style = "yellow"
    elif view.finished is not None:
        text, style = Text(view.finished, style="bold"), "green"
    else:
        text, style = Text(view.messages[-1] if view.messages else "running",
                           style="dim"), "blue"
    text.overflow = "ellipsis"  # wraps to the panel's lines, then cut
    return Panel(text, title="operator", title_align="left", border_style=style)


def operator_lines(view: SessionView, width: int) -> int:
    """Lines the operator panel's text needs at ``width`` columns (1 or 2)."""
    text = operator_panel(view).renderable
    assert isinstance(text, Text)
    return 1 if text.cell_len <= max(1, width - 4) else 2


def warnings_panel(view: SessionView, lines: int) -> Panel:
    """The last warnings, newest last."""
    items = list(view.warnings)[-max(1, lines):]
    body = Text("\n".join(items) if items else "none", style="yellow" if items else "dim",
                no_wrap=True, overflow="ellipsis")
    return Panel(body, title="warnings", title_align="left")


def key_help(view: SessionView) -> list[tuple[str, str]]:
    """The keys that do something now, and what they do."""
    if not view.keys_enabled:
        return [("", "no keyboard (stdin is not a terminal): prompts continue by themselves")]
    if view.finished is not None:
        return []
    if view.review is not None:
        return [("a/Enter", "accept"), ("r", "reject and re-run"), ("q", "stop safely")]
    if view.prompt is not None:
        return [("Enter", "start"), ("q", "stop safely")]
    keys = [("p", "resume" if view.paused else
             "cancel the pause" if view.pause_requested else "pause")]
    running = view.running
    if running is not None and not running.is_trial and not view.paused:
        keys.append(("s", "skip the rest of the break"))
    if running is not None and running.is_trial:
        keys.append(("r", "reject this trial (re-run)"))
    keys.append(("q", "stop safely (resumable)"))
    return keys


def keys_bar(view: SessionView) -> Text:
    """One line naming each key and what it does."""
    text = Text(" keys: ", style="dim", no_wrap=True, overflow="ellipsis")
    for key, what in key_help(view):
        if key:
            text.append(f" {key} ", "bold reverse")
        text.append(f" {what}   ")
    return text


def screen(view: SessionView, height: int, width: int | None = None) -> Layout:
    """The whole screen for a terminal ``height`` lines tall (and ``width`` columns: a
    prompt longer than the line gets a second one)."""
    with view.lock:
        warn_lines = 2 if height < 36 else 3
        asks = 1 if width is None else operator_lines(view, width)
        layout = Layout()
        layout.split_column(
            Layout(header(view), name="header", size=1),
            Layout(name="body", ratio=1),
            Layout(operator_panel(view), name="operator", size=2 + asks),
            Layout(warnings_panel(view, warn_lines), name="warnings", size=warn_lines + 2),
            Layout(keys_bar(view), name="keys", size=1))
        layout["body"].split_row(Layout(name="left"), Layout(name="right"))
        layout["left"].split_column(Layout(now_panel(view), name="now", size=7),
                                    Layout(timeline_panel(view), name="timeline"))
        layout["right"].split_column(Layout(live_panel(view), name="live", size=6),
                                     Layout(optimiser_panel(view), name="optimiser"))
        return layout


def panels(view: SessionView) -> Iterable[RenderableType]:
    """Every part of the screen, in order, for a console without a fixed height."""
    yield header(view)
    yield now_panel(view)
    yield timeline_panel(view)
    yield live_panel(view)
    yield optimiser_panel(view)
    yield operator_panel(view)
    yield warnings_panel(view, 4)
    yield keys_bar(view)

"""``mode=plan``: print a day's timeline and what a run would do now, touching nothing.

The preview reads the config and the journal (never the device, never a write) and lists
every step the engine will run, in the engine's order, with its start offset and duration,
the totals, the drawn validation order and what a rerun would do now. Plain lines
(:func:`plan_lines`) without a terminal; a rich table (:func:`plan_table`) on one.
"""

from __future__ import annotations

import time

from rich import box
from rich.console import Console, Group, RenderableType
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from hilo_protocol.config.schema import AppConfig
from hilo_protocol.day_plan import Step
from hilo_protocol.engine.engine import step_prompt
from hilo_protocol.engine.session import (
    Prepared,
    describe_resume,
    incomplete_earlier_days,
    prepare,
)
from hilo_protocol.storage.events import EventName


def _clock(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}"


def _what(step: Step) -> str:
    what = step.kind.value
    if step.condition is not None:
        what += f" {step.condition}"
    if step.generation is not None:
        what += f" (generation {step.generation})"
    return what


def _what_short(step: Step) -> str:
    """:func:`_what` without the words the table's header says (fits 80 columns)."""
    if step.condition is not None:
        return str(step.condition)
    if step.generation is not None:
        return f"generation {step.generation}"
    return step.kind.value


def resume_details(prep: Prepared) -> list[str]:
    """What a run would do now beyond :func:`describe_resume`: a cut-short trial or break."""
    out = []
    for step in prep.plan.steps:
        start = prep.progress.pending_start(step.id)
        if start is None:
            continue
        if start["event"] == EventName.trial_started:
            out.append(f"{step.id} was cut short: it is journaled as aborted and re-run with "
                       f"the same candidate (attempt {start.get('attempt', 1) + 1})")
        else:
            left = step.duration_s - (time.time() - float(start.get("started_at", 0.0)))
            left = min(step.duration_s, max(0.0, left))
            out.append(f"{step.id} was cut short: it resumes with {_clock(left)} left")
    return out


def _asks(app: AppConfig, prep: Prepared, step: Step) -> bool:
    return step_prompt(app.protocol.prompts, prep.plan, step) is not None


def _now(prep: Prepared) -> str:
    """What a run would do now; for a day whose earlier days are not complete, that."""
    missing = incomplete_earlier_days(prep)
    if not missing:
        return describe_resume(prep)
    days = ", ".join(map(str, missing))
    return (f"day {prep.app.day} cannot start yet: day {days} must complete first "
            f"(run day={missing[0]}); the plan above is day {prep.app.day} as it will run then")


def _operator_line(app: AppConfig) -> str:
    prompts = ", ".join(str(p) for p in app.protocol.prompts) or "none"
    review = "each trial is reviewed (a accept / r reject)" if app.protocol.review else \
        "no trial review"
    return (f"operator: prompts before {prompts} (Enter on a terminal; continue at once "
            f"without one); {review}")


def _totals(prep: Prepared) -> tuple[float, float]:
    total = prep.plan.duration_s
    walking = sum(s.duration_s for s in prep.plan.steps if s.is_trial)
    return total, walking


def plan_lines(app: AppConfig) -> list[str]:
    """The plan preview as text lines (read-only: no device, no data written)."""
    prep = prepare(app, check_earlier_days=False)
    lines = [f"study {app.protocol.name} · participant {app.participant.id} · day {app.day} "
             f"of {app.protocol.days} · device {app.device.name}",
             f"data folder: {prep.folder.root}"]
    missing = incomplete_earlier_days(prep)
    if missing:
        lines.append(f"note: day {', '.join(map(str, missing))} must complete first "
                     f"(run day={missing[0]}); this is day {app.day} as it will run then")
    lines.append("")
    elapsed = 0.0
    id_width = max((len(s.id) for s in prep.plan.steps), default=0)
    what_width = max((len(_what(s)) for s in prep.plan.steps), default=0)
    for step in prep.plan.steps:
        done = "done" if prep.progress.is_done(step.id) else "    "
        asks = "  asks the operator (Enter)" if _asks(app, prep, step) else ""
        lines.append(f"{_clock(elapsed)}  {done}  {step.id:<{id_width}}  "
                     f"{_what(step):<{what_width}}  {_clock(step.duration_s)}{asks}")
        elapsed += step.duration_s
    total, trials = _totals(prep)
    left = sum(s.duration_s for s in prep.plan.steps if not prep.progress.is_done(s.id))
    lines += ["", f"total {_clock(total)} (walking {_clock(trials)}, "
              f"breaks {_clock(total - trials)}) in {len(prep.plan.steps)} steps; "
              f"{_clock(left)} left"]
    for r, order in enumerate(prep.plan.validation_order, start=1):
        lines.append(f"validation round {r}: " + ", ".join(str(c) for c in order))
    lines.append(_operator_line(app))
    lines.append(f"now: {_now(prep)}")
    lines += [f"     {line}" for line in resume_details(prep)]
    return lines


def plan_table(app: AppConfig) -> RenderableType:
    """The plan preview as rich renderables (read-only, like :func:`plan_lines`)."""
    prep = prepare(app, check_earlier_days=False)
    table = Table(title=f"study {app.protocol.name} · participant {app.participant.id} · "
                  f"day {app.day} of {app.protocol.days} · device {app.device.name}",
                  title_justify="left", expand=False, box=box.SIMPLE_HEAD, pad_edge=False,
                  show_edge=False, padding=(0, 1, 0, 0))
    # Step ids are never cut: an 80-column terminal holds the longest
    # (d2/validation/round3/no_assistance) beside the other columns.
    table.add_column("start", justify="right", no_wrap=True)
    table.add_column("", no_wrap=True)
    table.add_column("step", no_wrap=True, overflow="fold")
    table.add_column("what", no_wrap=True)
    table.add_column("length", justify="right", no_wrap=True)
    table.add_column("asks", no_wrap=True)
    elapsed, phase = 0.0, None
    for step in prep.plan.steps:
        if step.phase != phase:
            if phase is not None:
                table.add_section()
            phase = step.phase
        done = prep.progress.is_done(step.id)
        table.add_row(_clock(elapsed), "✓" if done else "", step.id, _what_short(step),
                      _clock(step.duration_s), "Enter" if _asks(app, prep, step) else "",
                      style="dim" if done else ("cyan" if not step.is_trial else None))
        elapsed += step.duration_s
    total, trials = _totals(prep)
    left = sum(s.duration_s for s in prep.plan.steps if not prep.progress.is_done(s.id))
    totals = Text.assemble(("total ", "dim"), (_clock(total), "bold"),
                           f"  (walking {_clock(trials)}, breaks {_clock(total - trials)}) in "
                           f"{len(prep.plan.steps)} steps; ", (_clock(left), "bold"), " left")
    order = Table(title="validation order", title_justify="left")
    order.add_column("round", justify="right")
    order.add_column("conditions in order")
    for r, conditions in enumerate(prep.plan.validation_order, start=1):
        order.add_row(str(r), ", ".join(str(c) for c in conditions))
    now = Text(_now(prep), style="bold")
    for line in resume_details(prep):
        now.append(f"\n{line}", style="yellow")
    missing = incomplete_earlier_days(prep)
    notes = [Text(f"note: day {', '.join(map(str, missing))} must complete first (run "
                  f"day={missing[0]}); this is day {app.day} as it will run then",
                  style="bold yellow")] if missing else []
    return Group(*notes, table, totals, Text(f"data folder: {prep.folder.root}", style="dim"),
                 order, Text(_operator_line(app)), Panel(now, title="now", title_align="left"))


def print_plan(app: AppConfig, rich: bool = False, force_terminal: bool = False) -> None:
    """Print the preview: a rich table if ``rich``, else :func:`plan_lines`."""
    if rich:
        Console(force_terminal=True if force_terminal else None).print(plan_table(app))
    else:
        print("\n".join(plan_lines(app)))

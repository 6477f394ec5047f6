"""The end-of-day summary: best stiffness, last mean, validation costs, where the data are.

Built from the journal's events alone (:func:`day_summary`), printed as plain lines
(:meth:`DaySummary.lines`, for logs and pipes) or as a rich table (:meth:`DaySummary.table`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hilo_protocol.console.state import k_text
from hilo_protocol.engine.progress import progress_from_events
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

if TYPE_CHECKING:
    from rich.console import RenderableType


def count(n: int, noun: str) -> str:
    """``1 trial``, ``2 trials``, ``0 trials``: a number with its noun, in the right number."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


@dataclass
class DaySummary:
    """What a finished (or stopped) day produced."""

    study: str
    participant: str
    day: int
    complete: bool
    best: dict[str, Any] | None  # {"step", "stiffness", "cost"}, lowest cost so far
    last_mean: list[float] | None
    validation: dict[str, list[float]] = field(default_factory=dict)  # condition → costs
    final: dict[str, float] = field(default_factory=dict)  # condition → cost
    trials: int = 0
    folder: Path | None = None
    recordings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        """The summary as plain text lines (no control codes)."""
        state = "complete" if self.complete else "not complete"
        out = [f"day {self.day} {state} for {self.participant} ({self.study}): "
               f"{count(self.trials, 'trial')} today"]
        if self.best is not None:
            out.append(f"  best stiffness: {k_text(self.best['stiffness'])} Nm/rad "
                       f"(cost {self.best['cost']:.4f}, {self.best['step']})")
        out.append(f"  last mean:      {k_text(self.last_mean)} Nm/rad")
        for condition, costs in self.validation.items():
            mean = sum(costs) / len(costs)
            each = ", ".join(f"{c:.4f}" for c in costs)
            out.append(f"  validation {condition:<14} mean {mean:.4f} over {len(costs)} "
                       f"({each})")
        for condition, cost in self.final.items():
            out.append(f"  final {condition:<19} {cost:.4f}")
        if self.folder is not None:
            files = "journal.jsonl, trials.csv" + (", recordings/" if self.recordings else "")
            out.append(f"  data: {self.folder} ({files})")
            for name in self.recordings:
                out.append(f"    recordings/{name}")
        return out

    def table(self) -> RenderableType:
        """The summary as a rich panel with a table of the validation costs."""
        from rich.console import Group  # rich only for the rich console's summary
        from rich.panel import Panel
        from rich.table import Table
        from rich.text import Text

        head = Table.grid(padding=(0, 2))
        head.add_column(style="dim")
        head.add_column()
        if self.best is not None:
            head.add_row("best stiffness", f"{k_text(self.best['stiffness'])} Nm/rad  "
                         f"cost {self.best['cost']:.4f}  ({self.best['step']})")
        head.add_row("last mean", f"{k_text(self.last_mean)} Nm/rad")
        head.add_row("trials today", str(self.trials))
        parts: list[RenderableType] = [head]
        if self.validation or self.final:
            table = Table(title="validation costs", title_justify="left")
            table.add_column("condition")
            table.add_column("mean", justify="right")
            table.add_column("rounds", justify="right")
            for condition, costs in self.validation.items():
                table.add_row(condition, f"{sum(costs) / len(costs):.4f}",
                              ", ".join(f"{c:.4f}" for c in costs))
            for condition, cost in self.final.items():
                table.add_row(f"final: {condition}", f"{cost:.4f}", "")
            parts.append(table)
        if self.folder is not None:
            files = "journal.jsonl, trials.csv" + (", recordings/" if self.recordings else "")
            parts.append(Text.assemble(("data  ", "dim"), str(self.folder),
                                       (f" ({files})", "dim")))
        state = "complete" if self.complete else "stopped — rerun the same command to resume"
        return Panel(Group(*parts), title=f"day {self.day} {state} · {self.participant} · "
                     f"{self.study}", title_align="left")


def day_summary(events: list[Event], study: str, participant: str, day: int,
                folder: Path | None = None) -> DaySummary:
    """The summary of ``day`` from the journal's ``events``."""
    progress = progress_from_events(events)
    best = progress.best()
    rejected = {(e["step"], e.get("attempt")) for e in events
                if e["event"] == EventName.trial_rejected}
    summary = DaySummary(study, participant, day, day in progress.days_completed,
                         None if best is None else {"step": best["step"],
                                                    "stiffness": best["trained_stiffness"],
                                                    "cost": best["cost"]["total"]},
                         progress.last_mean(), folder=folder)
    for e in events:
        if e["event"] != EventName.trial_completed or e.get("day") != day or \
                (e["step"], e.get("attempt")) in rejected:
            continue
        summary.trials += 1
        if e.get("phase") == "validation":
            summary.validation.setdefault(str(e["condition"]), []).append(e["cost"]["total"])
        elif e.get("phase") == "final":
            summary.final[str(e["condition"])] = e["cost"]["total"]
    if folder is not None and (folder / "recordings").is_dir():
        summary.recordings = sorted(p.name for p in (folder / "recordings").glob(
            f"d{day}-*.mcap"))
    return summary

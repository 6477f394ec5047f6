"""The operator's console: a rich live view of a session and the keyboard to steer it.

- :mod:`~hilo_protocol.console.state`: :class:`SessionView`, the screen's model, folded
  from the engine's events and samples (no terminal needed; tests drive it directly).
- :mod:`~hilo_protocol.console.view`: the rich Layout drawn from it.
- :mod:`~hilo_protocol.console.control`: :class:`KeyOperator`, keys → engine commands,
  prompts that wait for Enter, trial reviews that wait for a/r (auto-accept on timeout).
- :mod:`~hilo_protocol.console.keys`: cbreak mode and the key-reader thread.
- :mod:`~hilo_protocol.console.live`: :class:`LiveConsole` and :func:`run_live`.
- :mod:`~hilo_protocol.console.summary`: the end-of-day summary, plain or rich.

See ``docs/console.md``.
"""

from typing import TYPE_CHECKING

from hilo_protocol.lazy import lazy_exports

if TYPE_CHECKING:
    from hilo_protocol.console.control import REVIEW_TIMEOUT_S, KeyOperator
    from hilo_protocol.console.live import LiveConsole, run_live
    from hilo_protocol.console.state import SessionView
    from hilo_protocol.console.summary import DaySummary, day_summary

# imported on first use: console=plain prints the day's summary without loading rich
__getattr__ = lazy_exports(__name__, {
    "REVIEW_TIMEOUT_S": "control", "KeyOperator": "control", "LiveConsole": "live",
    "run_live": "live", "SessionView": "state", "DaySummary": "summary",
    "day_summary": "summary"})

__all__ = ["REVIEW_TIMEOUT_S", "DaySummary", "KeyOperator", "LiveConsole", "SessionView",
           "day_summary", "run_live"]

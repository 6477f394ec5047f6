"""The plain console: timestamped log lines of the engine's events, never waiting for a key.

Used without a terminal (CI, piped output) or with ``console=plain``. Lines go to stderr
through :mod:`logging`; nothing here writes a control code or reads the keyboard.
:class:`PlainOperator` continues at every prompt (logging it) and accepts every trial.
"""

from __future__ import annotations

import logging
import sys
import time

from hilo_protocol.core_types import SampleBlock
from hilo_protocol.day_plan import Step
from hilo_protocol.engine.operator import AutoOperator
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

log = logging.getLogger("hilo_protocol")


def setup_logging(level: int = logging.INFO) -> None:
    """Timestamped lines on stderr, for the operator and for logs of unattended runs."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s",
                                           datefmt="%H:%M:%S"))
    root = logging.getLogger("hilo_protocol")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def _k(values: list[float]) -> str:
    return f"K=(hip {values[0]:6.1f}, knee {values[1]:6.1f})"


def _label(event: Event) -> str:
    if event.get("generation"):
        return f"gen {event['generation']} cand {event['candidate'] + 1}"
    return str(event.get("condition", ""))


class PlainOperator(AutoOperator):
    """No one at the keyboard: log each prompt and continue at once; accept every trial."""

    def confirm(self, prompt: str) -> None:
        """Log the prompt and continue."""
        log.info("prompt: %s — continuing (no terminal)", prompt)


class PlainConsole:
    """Observer that logs one line per meaningful event."""

    #: The name an ``observer_failed`` event gives it.
    observer_name = "plain console"

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """Samples are not logged line by line."""

    def on_event(self, event: Event) -> None:
        """Log the event as one readable line."""
        kind = event["event"]
        step = event.get("step", "")
        if kind == EventName.trial_started:
            k = event["stiffness"]
            log.info("%-28s started %-14s attempt %d, K=[[%.0f, %.0f], [%.0f, %.0f]]", step,
                     _label(event), event.get("attempt", 1), k[0][0], k[0][1], k[1][0], k[1][1])
        elif kind == EventName.trial_completed:
            c = event["cost"]
            log.info("%-28s %-14s %s cost %.4f (effort %.4f, tracking %.4f, stiffness %.4f)",
                     step, _label(event), _k(event["trained_stiffness"]), c["total"],
                     c["effort"], c["tracking"], c["stiffness"])
        elif kind == EventName.generation_asked:
            log.info("generation %d asked: %d candidates", event["generation"],
                     len(event["candidates"]))
        elif kind == EventName.generation_told:
            log.info("generation %d done: mean %s, sigma %.1f", event["generation"],
                     _k(event["mean"]), event["sigma"])
        elif kind == EventName.break_started:
            log.info("%-28s break of %.0f s", step, event["duration_s"])
        elif kind == EventName.break_completed:
            how = "skipped by the operator" if event.get("skipped") else "done"
            log.info("%-28s break %s after %.0f s", step, how, event.get("rested_s", 0.0))
        elif kind == EventName.trial_aborted:
            log.warning("%-28s aborted: %s", step, event["reason"])
        elif kind == EventName.trial_rejected:
            log.warning("%-28s rejected by the operator; re-run with the same candidate", step)
        elif kind == EventName.session_paused:
            log.info("paused%s; device in safe state", f" before {step}" if step else "")
        elif kind == EventName.session_resumed:
            log.info("resumed")
        elif kind == EventName.session_started:
            log.info("session started: pid %s, version %s, config copy %s", event.get("pid"),
                     event.get("version"), event.get("config_file"))
        elif kind == EventName.day_planned:
            log.info("day %d planned: %d steps, %.0f s", event["day"], len(event["steps"]),
                     event["duration_s"])
        elif kind == EventName.config_change_accepted:
            log.warning("configuration change accepted: %s", "; ".join(event["changes"]))
        elif kind == EventName.session_interrupted:
            log.warning("session interrupted: %s", event.get("reason"))
        elif kind == EventName.day_completed:
            best = event.get("best")
            if best:
                log.info("day %d complete: best %s (cost %.4f, %s); last mean %s",
                         event["day"], _k(best["stiffness"]), best["cost"], best["step"],
                         _k(event["last_mean"]) if event.get("last_mean") else "-")
            else:
                log.info("day %d complete", event["day"])


def print_summary_lines(lines: list[str]) -> None:
    """Print the end-of-day summary on stdout, plain."""
    sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()

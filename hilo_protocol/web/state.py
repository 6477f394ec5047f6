"""What the participant's feedback page shows, folded from the engine's events and samples.

:class:`FeedbackState` is the engine observer. Its two callbacks only append the event or
the block (and the arrival time) to an inbox and return: no lock, no numpy, no I/O, so
the 100 Hz loop never waits for the page. The feedback server's ticker thread calls
:meth:`FeedbackState.frame` at the page's rate; that folds the inbox into

- the operator console's :class:`~hilo_protocol.console.state.SessionView` (reused for
  where the session is, what comes next and the time left in the step and the day),
- the score counters of the current and the last trial, and
- a few seconds of the displayed leg's samples,

and returns one JSON-ready frame: everything the page draws, complete in itself, so a
dropped frame costs nothing.

**Replay.** Devices deliver samples in blocks (the simulator: ``device.options.block_s``,
1 s by default) once the block is complete. To show a smooth pose, each block is played
back at its own timestamps from the moment it arrived: the frame at wall time ``now``
shows the sample at trial time ``t_end − span + (now − arrived)`` of the newest block
(held at ``t_end`` if the next block is late). The pose on the page therefore lags the
participant by one block (1 s with ``block_s: 1.0``, 0.1 s with ``block_s: 0.1``).

**Score.** ``100 × (samples inside the dead band) / (samples counted)`` for the displayed
leg, counting the same samples as the trial's cost (those after the first ``discard_s``
seconds). A sample is inside when the tracking error after the dead band is zero at both
joints, i.e. the pose is within ``controller.dead_band_deg`` of the closest point of the
path at the hip and at the knee: the green band the page draws. 100 = the whole trial
inside the band.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from hilo_protocol.config.schema import AppConfig, FeedbackLeg, Phase
from hilo_protocol.console.state import SessionView
from hilo_protocol.core_types import LEGS, SampleBlock
from hilo_protocol.day_plan import DayPlan, Step
from hilo_protocol.reference_path import ReferencePath
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

log = logging.getLogger("hilo_protocol")

#: Seconds of the pose's trail drawn behind it.
TRAIL_S = 0.5
#: Seconds of samples kept for replay and the trail.
BUFFER_S = 4.0
#: Decimal places of the angles (degrees) sent to the page.
DIGITS = 2


def inside_dead_band(tracking_error: np.ndarray) -> np.ndarray:
    """True where the error after the dead band is zero at both joints (``(..., 2)``)."""
    return np.all(np.asarray(tracking_error) == 0.0, axis=-1)


def score_percent(inside: int, counted: int) -> float | None:
    """The score: 100 × the share of counted samples inside the dead band (None: none)."""
    return None if counted <= 0 else 100.0 * inside / counted


def leg_index(app: AppConfig) -> int:
    """Index (0 left, 1 right) of the leg ``feedback.leg`` names."""
    leg = app.feedback.leg
    name = str(app.participant.trained_leg) if leg == FeedbackLeg.trained else str(leg)
    return LEGS.index(name)


def step_title(step: Step, plan: DayPlan, popsize: int) -> str:
    """The participant's name for a step, e.g. ``Bout 2 · Trial 3 of 7``."""
    if not step.is_trial:
        return "Break"
    if step.phase == Phase.optimisation:
        return f"Bout {step.bout} · Trial {step.trial} of {popsize}"
    if step.phase == Phase.validation:
        same = [s for s in plan.steps if s.is_trial and s.phase == Phase.validation
                and s.round == step.round]
        return f"Test round {step.round} · Trial {same.index(step) + 1} of {len(same)}"
    if step.phase == Phase.familiarisation:
        return "Practice walk"
    return "Final trial"


def _block_of(step: Step) -> tuple[str, Any] | None:
    """The group of trials a step belongs to and its label: a bout or a test round."""
    if step.is_trial and step.phase == Phase.optimisation:
        return "bout", (step.day, step.bout)
    if step.is_trial and step.phase == Phase.validation:
        return "round", (step.day, step.round)
    return None


@dataclass
class _Block:
    """One block of samples as the ticker keeps it (displayed leg only, degrees)."""

    arrived: float  # monotonic seconds when the engine handed it over
    t_end: float  # trial time of its last sample
    span: float  # seconds it covers


class TickerFailed(RuntimeError):
    """The feedback server's ticker could not build a frame (its error in the message)."""


class FeedbackState:
    """The page's model of one session (an :class:`~hilo_protocol.engine.Observer`).

    ``on_event`` and ``on_samples`` run on the engine's thread and only append to the
    inbox; :meth:`frame` runs on the feedback server's ticker thread (one thread only).
    A ticker that failed (:meth:`ticker_failed`) makes the next ``on_event`` or
    ``on_samples`` raise :class:`TickerFailed`, on the engine's thread: the page is then
    detached and its failure journaled as ``observer_failed``, as for any observer.
    """

    #: The name an ``observer_failed`` event gives it.
    observer_name = "feedback page"

    def __init__(self, app: AppConfig, plan: DayPlan, path: ReferencePath,
                 history: list[Event] | None = None) -> None:
        self.app = app
        self.plan = plan
        self.rate_hz = float(app.device.rate_hz)
        self.leg = leg_index(app)
        self._inbox: collections.deque[tuple[str, float, Any, Any]] = collections.deque()
        self._fold_time: float | None = None  # the arrival time of the event being folded
        self.view = SessionView(app, plan, history, monotonic=self._monotonic)
        self._path_points = np.round(np.degrees(path.points), DIGITS).tolist()
        self._steps = {s.id: s for s in plan.steps}
        self._seq = 0
        # the displayed leg's recent samples: trial time, pose, closest point, inside flag
        self._t = np.zeros(0)
        self._pose = np.zeros((0, 2))
        self._ref = np.zeros((0, 2))
        self._inside = np.zeros(0, dtype=bool)
        self._block: _Block | None = None
        self._counted = 0
        self._counted_inside = 0
        self._last_score: float | None = None
        self._previous_score: float | None = None  # restored when the last trial is rejected
        self._discard_s = 0.0
        #: A line logged when the session starts (the page's address, for the operator).
        self.announce: str | None = None
        self.url: str | None = None  # the page's address, once its server is up
        #: The ticker's first failure, not yet reported to the engine's thread.
        self._ticker_failure: BaseException | None = None
        self._ticker_reported = False

    # -- observer (engine thread): append and return -----------------------------------
    def on_event(self, event: Event) -> None:
        """Queue a journaled event for the ticker."""
        self._raise_ticker_failure()
        self._inbox.append(("event", time.monotonic(), event, None))

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """Queue a block of samples for the ticker."""
        self._raise_ticker_failure()
        self._inbox.append(("samples", time.monotonic(), step, block))

    def ticker_failed(self, error: BaseException) -> None:
        """The ticker's thread could not build a frame (the first failure is kept)."""
        if self._ticker_failure is None:
            self._ticker_failure = error

    def _raise_ticker_failure(self) -> None:
        error = self._ticker_failure
        if error is not None and not self._ticker_reported:
            self._ticker_reported = True
            raise TickerFailed(f"the page's ticker cannot build a frame "
                               f"({type(error).__name__}: {error})") from error

    # -- the page's data (ticker thread) -------------------------------------------------
    def path_message(self) -> dict[str, Any]:
        """What the page needs once per connection: the path, the dead band, the options."""
        return {
            "points": self._path_points,
            "dead_band_deg": float(self.app.controller.dead_band_deg),
            "leg": LEGS[self.leg],
            "trained_leg": str(self.app.participant.trained_leg),
            "show_score": bool(self.app.feedback.show_score),
            "participant": self.app.participant.id,
        }

    def _monotonic(self) -> float:
        return self._fold_time if self._fold_time is not None else time.monotonic()

    def _drain(self) -> None:
        while True:
            try:
                kind, arrived, a, b = self._inbox.popleft()
            except IndexError:
                return
            if kind == "event":
                self._fold_event(a, arrived)
            else:
                self._fold_samples(a, b, arrived)

    def _fold_event(self, event: Event, arrived: float) -> None:
        self._fold_time = arrived
        try:
            self.view.on_event(event)
        finally:
            self._fold_time = None
        kind = event["event"]
        if kind == EventName.session_started and self.announce:
            log.info("%s", self.announce)  # inside the console's screen, once it is up
        elif kind == EventName.trial_started:
            step = self._steps.get(event.get("step", ""))
            self._discard_s = step.discard_s if step is not None else 0.0
            self._reset_samples()
        elif kind == EventName.trial_completed:
            self._previous_score = self._last_score
            self._last_score = score_percent(self._counted_inside, self._counted)
            self._reset_samples()
        elif kind == EventName.trial_rejected:
            self._last_score = self._previous_score
        elif kind == EventName.trial_aborted:
            self._reset_samples()

    def _reset_samples(self) -> None:
        self._t = np.zeros(0)
        self._pose = np.zeros((0, 2))
        self._ref = np.zeros((0, 2))
        self._inside = np.zeros(0, dtype=bool)
        self._block = None
        self._counted = self._counted_inside = 0

    def _fold_samples(self, step: Step, block: SampleBlock, arrived: float) -> None:
        n = len(block)
        if n == 0:
            return
        last = slice(n - 1, n)  # the console's view needs only the newest sample's time
        self.view.on_samples(step, SampleBlock(block.time_s[last], block.angle[last],
                                               block.reference[last],
                                               block.tracking_error[last],
                                               block.torque[last], block.phase[last]))
        t = np.asarray(block.time_s, dtype=float)
        inside = inside_dead_band(np.asarray(block.tracking_error)[:, self.leg, :])
        kept = t >= self._discard_s - 1e-9
        self._counted += int(kept.sum())
        self._counted_inside += int(inside[kept].sum())
        keep_from = t[-1] - BUFFER_S
        old = self._t >= keep_from
        self._t = np.concatenate([self._t[old], t])
        self._pose = np.concatenate([self._pose[old],
                                     np.degrees(np.asarray(block.angle)[:, self.leg, :])])
        self._ref = np.concatenate([self._ref[old],
                                    np.degrees(np.asarray(block.reference)[:, self.leg, :])])
        self._inside = np.concatenate([self._inside[old], inside])
        self._block = _Block(arrived, float(t[-1]), n / self.rate_hz)

    def play_time(self, now: float) -> float | None:
        """Trial time of the sample to show at monotonic ``now`` (None: no samples)."""
        b = self._block
        if b is None:
            return None
        return min(b.t_end, b.t_end - b.span + max(0.0, now - b.arrived))

    def _pose_fields(self, now: float) -> dict[str, Any]:
        t_play = self.play_time(now)
        if t_play is None or self._t.size == 0:
            return {"t": None, "pose": None, "ref": None, "inside": None, "trail": []}
        i = max(int(np.searchsorted(self._t, t_play + 1e-9, side="right")) - 1, 0)
        j = max(int(np.searchsorted(self._t, self._t[i] - TRAIL_S, side="left")), 0)
        return {
            "t": round(float(self._t[i]), 3),
            "pose": np.round(self._pose[i], DIGITS).tolist(),
            "ref": np.round(self._ref[i], DIGITS).tolist(),
            "inside": bool(self._inside[i]),
            "trail": np.round(self._pose[j:i + 1], DIGITS).tolist(),
        }

    def frame(self, now: float | None = None) -> dict[str, Any]:
        """Fold what arrived and describe the page at monotonic time ``now``."""
        now = time.monotonic() if now is None else now
        self._drain()
        view = self.view
        self._seq += 1
        with view.lock:
            running = view.running
            current = view.current()
            upcoming = view.upcoming()
            timing = view.step_time()
            day_left = view.day_left_s()
            paused, finished = view.paused, view.finished
            assisted = view.assisted
        popsize = self.app.optimizer.popsize
        frame: dict[str, Any] = {"seq": self._seq, "title": "", "next": None,
                                 "step_left_s": None, "step_s": None, "block": None,
                                 "block_left_s": None, "day_left_s": round(day_left, 2),
                                 "assisted": None}
        if finished is not None:
            frame["mode"] = "done" if finished == "day complete" else "stopped"
            frame["title"] = "Day complete" if frame["mode"] == "done" else "Session stopped"
        elif paused:
            frame["mode"], frame["title"] = "paused", "Paused"
        elif running is not None and timing is not None:
            frame["mode"] = "trial" if running.is_trial else "break"
            frame["title"] = step_title(running, self.plan, popsize)
            frame["step_left_s"] = round(timing[1] - timing[0], 2)
            frame["step_s"] = timing[1]
            if running.is_trial:
                frame["assisted"] = assisted
        elif current is not None:
            frame["mode"], frame["title"] = "waiting", "Get ready"
        else:
            frame["mode"], frame["title"] = "done", "Day complete"
        nxt = upcoming if running is not None else current
        if frame["mode"] in ("break", "waiting", "paused") and nxt is not None:
            frame["next"] = step_title(nxt, self.plan, popsize)
        if running is not None and running.is_trial and frame["mode"] == "trial":
            group = _block_of(running)
            if group is not None:
                frame["block"] = group[0]
                frame["block_left_s"] = round(self._block_left(group, timing), 2)
        frame.update(self._pose_fields(now) if frame["mode"] == "trial" else
                     {"t": None, "pose": None, "ref": None, "inside": None, "trail": []})
        frame["score"] = self._score_fields(frame["mode"], timing)
        return frame

    def _block_left(self, group: tuple[str, Any], timing: tuple[float, float] | None) -> float:
        with self.view.lock:
            left = sum(s.duration_s for s in self.plan.steps
                       if _block_of(s) == group and not self.view.progress.is_done(s.id))
        return max(0.0, left - (timing[0] if timing else 0.0))

    def _score_fields(self, mode: str, timing: tuple[float, float] | None) -> dict[str, Any]:
        def rounded(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else round(x, 1)

        current = starts_in = None
        if mode == "trial":
            current = score_percent(self._counted_inside, self._counted)
            elapsed = timing[0] if timing else 0.0
            if current is None:
                starts_in = round(max(0.0, self._discard_s - elapsed), 2)
        return {"current": rounded(current), "last": rounded(self._last_score),
                "starts_in_s": starts_in}

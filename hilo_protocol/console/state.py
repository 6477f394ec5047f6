"""What the operator's screen shows, folded from the engine's events and sample blocks.

No rendering and no terminal here: :class:`SessionView` is an engine observer that keeps
the figures the live view draws (where the session is, what comes next, the time left,
live tracking and torque, the optimiser's progress, the last warnings) and the operator
state the key handler sets (a prompt, a trial under review, a pause asked for). Every
method is thread-safe: the engine feeds it from the main thread, the key reader and the
screen's refresh thread read and write it from theirs.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from hilo_protocol.config.schema import AppConfig, Phase
from hilo_protocol.core_types import LEGS, SampleBlock
from hilo_protocol.day_plan import DayPlan, Step, compile_day
from hilo_protocol.engine.progress import Progress, progress_from_events
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

#: Samples kept for the live figures (seconds at the device's rate).
LIVE_WINDOW_S = 4.0


def hms(seconds: float | None) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour) of a duration; ``-`` for None."""
    if seconds is None:
        return "-"
    m, s = divmod(max(0, round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:d}:{s:02d}"


def k_text(values: list[float] | None) -> str:
    """``hip 123 · knee 45`` for a trained-leg stiffness pair (Nm/rad)."""
    if values is None:
        return "-"
    return f"hip {values[0]:.0f} · knee {values[1]:.0f}"


@dataclass
class TimelineRow:
    """One line of the day's timeline: a bout, a break, a validation round, a trial."""

    label: str
    steps: list[Step]
    done: int
    status: str  # "done", "current", "next" or "pending"

    @property
    def duration_s(self) -> float:
        """Planned duration of the row's steps."""
        return float(sum(s.duration_s for s in self.steps))


@dataclass
class CandidateRow:
    """One trial of the current generation."""

    number: int  # 1-based trial number in the bout
    applied: list[float]
    cost: float | None
    status: str  # "done", "running", "pending"


@dataclass
class OptimiserView:
    """The optimiser panel's figures."""

    generation: int | None
    generations: int
    sigma: float
    mean: list[float]
    best: dict[str, Any] | None  # {"stiffness", "cost", "step"}
    candidates: list[CandidateRow] = field(default_factory=list)
    name: str = "cmaes"  # optimizer.name (and preset for CMA-ES)
    recommended: list[float] | None = None  # when it differs from the mean
    status: dict[str, Any] = field(default_factory=dict)  # Optimizer.status() of the last tell
    next_generation: int | None = None  # today's first, while none has started


@dataclass
class LiveFigures:
    """Tracking error and assistance torque of the trained leg over the last stride."""

    error_deg: list[float] | None  # RMS (hip, knee), degrees
    torque_nm: list[float] | None  # RMS (hip, knee), Nm
    window: str  # "last stride" or "last 1.0 s"
    stiffness: list[list[float]] | None  # 2×2 in use, Nm/rad
    samples: int


def _row_key(step: Step) -> str:
    """The timeline row a step belongs to: its bout, its validation round, or itself."""
    if step.phase == Phase.optimisation and step.is_trial:
        return f"bout {step.bout}"
    if step.phase == Phase.validation and step.is_trial:
        return f"validation {step.round}"
    if not step.is_trial:
        return f"break·{step.id}"  # each break is a row of its own
    if step.phase == Phase.final:
        return f"final {step.condition}"
    return str(step.phase)


def _row_label(key: str) -> str:
    return "break" if key.startswith("break·") else key


def _rms(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.sqrt(np.mean(np.square(values), axis=0))]


class SessionView:
    """The screen's model of one session (an :class:`~hilo_protocol.engine.Observer`)."""

    def __init__(self, app: AppConfig, plan: DayPlan, history: list[Event] | None = None,
                 data_folder: str = "", monotonic: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time) -> None:
        self.app = app
        self.plan = plan
        self.data_folder = data_folder
        self._monotonic = monotonic
        self._wall = wall
        self.lock = threading.RLock()
        self.events: list[Event] = list(history or [])
        self.progress: Progress = progress_from_events(self.events)
        protocol = app.protocol
        day = cast(int, app.day)  # a number: day=all is expanded into days before a session
        days = {d: compile_day(protocol, app.participant.id, d, app.optimizer.popsize)
                .duration_s for d in range(1, protocol.days + 1) if d != day}
        self.later_days_s = sum(s for d, s in days.items() if d > day)
        self.study_s = sum(days.values()) + plan.duration_s
        self.generations = (protocol.days * protocol.optimisation.bouts_per_day
                            if Phase.optimisation in protocol.sequence else 0)
        # what the engine is doing
        self.running: Step | None = None  # the trial or break that has started
        self.started_mono: float | None = None
        self.sample_t = 0.0
        self.attempt = 1
        self.stiffness: list[list[float]] | None = None
        self.assisted = False
        self.paused = False
        self.finished: str | None = None  # "day complete" or "stopped: reason"
        # what the operator is doing (set by the key handler)
        self.prompt: str | None = None
        self.review: Event | None = None
        self.review_deadline: float | None = None
        self.pause_requested = False
        self.stop_requested = False
        self.keys_enabled = True
        # the last things worth the operator's eye
        self.warnings: collections.deque[str] = collections.deque(maxlen=8)
        self.messages: collections.deque[str] = collections.deque(maxlen=8)
        self._live: collections.deque[tuple[float, np.ndarray, np.ndarray]] = (
            collections.deque(maxlen=max(1, int(LIVE_WINDOW_S * app.device.rate_hz))))
        self._trained = LEGS.index(str(app.participant.trained_leg))
        #: The participant's feedback page, shown in the header (None: no page).
        self.feedback_url: str | None = None
        for event in self.events:  # earlier sessions of this day: their warnings stay
            if event.get("day") == app.day:
                self._note(event)
        self.messages.clear()

    # -- observer --------------------------------------------------------------------
    def on_event(self, event: Event) -> None:
        """Fold one journaled event into the view."""
        with self.lock:
            self.events.append(event)
            self.progress.extend(self.events)
            kind = event["event"]
            if kind in (EventName.trial_started, EventName.break_started):
                self.running = self._step(event["step"])
                self.started_mono = self._monotonic()
                self.sample_t = 0.0
                if kind == EventName.trial_started:
                    self.attempt = int(event.get("attempt", 1))
                    self.stiffness = event.get("stiffness")
                    self.assisted = bool(np.any(np.asarray(self.stiffness or 0.0) > 0))
                    self._live.clear()
            elif kind in (EventName.trial_completed, EventName.trial_aborted,
                          EventName.break_completed, EventName.break_interrupted):
                self.running = None
                self.started_mono = None
            elif kind == EventName.session_paused:
                self.paused, self.pause_requested = True, False
            elif kind == EventName.session_resumed:
                self.paused = False
            elif kind == EventName.day_completed:
                self.finished = "day complete"
            elif kind == EventName.session_interrupted:
                self.finished = f"stopped safely ({event.get('reason', '')}) — rerun to resume"
                self.paused = False
            self._note(event)

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """Keep the last few seconds of the trained leg's error and torque."""
        if len(block) == 0:
            return
        with self.lock:
            self.sample_t = float(block.time_s[-1]) + 1.0 / self.app.device.rate_hz
            err = np.asarray(block.tracking_error)[:, self._trained, :]
            torque = np.asarray(block.torque)[:, self._trained, :]
            for i in range(len(block)):
                self._live.append((float(block.phase[i]), err[i], torque[i]))

    def _note(self, event: Event) -> None:
        kind, step = event["event"], event.get("step", "")
        stamp = str(event.get("time", ""))[11:19]
        if kind == EventName.trial_aborted:
            self.warnings.append(f"{stamp} {step} aborted: {event.get('reason')}")
        elif kind == EventName.trial_rejected:
            self.warnings.append(f"{stamp} {step} rejected by the operator; re-run")
        elif kind == EventName.session_interrupted:
            self.warnings.append(f"{stamp} session stopped: {event.get('reason')}")
        elif kind == EventName.config_change_accepted:
            self.warnings.append(f"{stamp} configuration change accepted")
        elif kind == EventName.break_completed and event.get("skipped"):
            self.messages.append(f"{stamp} {step} skipped by the operator")
        elif kind == EventName.trial_completed:
            self.messages.append(f"{stamp} {step} cost {event['cost']['total']:.4f}")
        elif kind == EventName.session_started:
            self.messages.append(f"{stamp} {event.get('message', 'session started')}")

    def warn(self, text: str) -> None:
        """Add a warning line (log records of level WARNING and above)."""
        with self.lock:
            self.warnings.append(f"{time.strftime('%H:%M:%S')} {text}")

    # -- where the session is ----------------------------------------------------------
    def _step(self, step_id: str) -> Step | None:
        return next((s for s in self.plan.steps if s.id == step_id), None)

    def current(self) -> Step | None:
        """The step running now, or else the one the engine does next (None when done)."""
        with self.lock:
            if self.running is not None:
                return self.running
            return next((s for s in self.plan.steps if not self.progress.is_done(s.id)), None)

    def upcoming(self) -> Step | None:
        """The step after :meth:`current`."""
        with self.lock:
            current = self.current()
            if current is None:
                return None
            later = self.plan.steps[self.plan.index(current.id) + 1:]
            return next((s for s in later if not self.progress.is_done(s.id)), None)

    def step_time(self) -> tuple[float, float] | None:
        """(elapsed, planned) seconds of the running step, or None between steps."""
        with self.lock:
            step = self.running
            if step is None:
                return None
            if step.is_trial:
                elapsed = self.sample_t
                if self.app.realtime and self.started_mono is not None:
                    elapsed = max(elapsed, self._monotonic() - self.started_mono)
            else:
                start = self.progress.started.get(step.id, {}).get("started_at")
                elapsed = self._wall() - float(start) if start is not None else 0.0
            return min(max(elapsed, 0.0), step.duration_s), step.duration_s

    def day_left_s(self) -> float:
        """Planned seconds left today (the running step counted by its time left)."""
        with self.lock:
            left = sum(s.duration_s for s in self.plan.steps if not self.progress.is_done(s.id))
            timing = self.step_time()
            return left - (timing[0] if timing else 0.0)

    def study_left_s(self) -> float:
        """Planned seconds left in the whole study (today and the later days)."""
        return self.day_left_s() + self.later_days_s

    def timeline(self) -> list[TimelineRow]:
        """The day's steps grouped into rows, each marked done, current, next or pending."""
        with self.lock:
            groups: list[tuple[str, list[Step]]] = []
            for step in self.plan.steps:
                key = _row_key(step)
                if groups and groups[-1][0] == key:
                    groups[-1][1].append(step)
                else:
                    groups.append((key, [step]))
            current = self.current()
            rows: list[TimelineRow] = []
            seen_current = False
            for label, steps in groups:
                done = sum(self.progress.is_done(s.id) for s in steps)
                if done == len(steps):
                    status = "done"
                elif current is not None and current in steps:
                    status, seen_current = "current", True
                elif seen_current and not any(r.status == "next" for r in rows):
                    status = "next"
                else:
                    status = "pending"
                rows.append(TimelineRow(_row_label(label), steps, done, status))
            return rows

    def device_status(self) -> str:
        """What the device is doing, in the operator's words."""
        with self.lock:
            if self.finished is not None:
                return "safe state" if self.finished.startswith("stopped") else "idle"
            if self.paused:
                return "safe state (paused)"
            step = self.running
            if step is None:
                return "waiting"
            if not step.is_trial:
                return "unloaded (break)"
            return "assisting" if self.assisted else "transparent (no assistance)"

    # -- figures -----------------------------------------------------------------------
    def live(self) -> LiveFigures:
        """RMS of tracking error and torque over the last complete stride (else 1 s)."""
        with self.lock:
            samples = list(self._live)
            stiffness = self.stiffness
        if not samples:
            return LiveFigures(None, None, "no samples yet", stiffness, 0)
        phase = np.array([s[0] for s in samples])
        err = np.array([s[1] for s in samples])
        torque = np.array([s[2] for s in samples])
        wraps = np.flatnonzero(np.diff(phase) < -0.5) + 1
        if len(wraps) >= 2:
            sl, window = slice(wraps[-2], wraps[-1]), "last stride"
        else:
            n = max(1, int(self.app.device.rate_hz))
            sl, window = slice(-n, None), f"last {min(len(samples), n) / n:.1f} s"
        return LiveFigures([float(np.degrees(v)) for v in _rms(err[sl])], _rms(torque[sl]),
                           window, stiffness, len(samples))

    def optimiser(self) -> OptimiserView:
        """Generation g of G, σ, mean, best so far and this generation's trials."""
        with self.lock:  # the engine's thread folds events into the progress meanwhile
            return self._optimiser(self.progress, self.current())

    def _optimiser(self, progress: Progress, current: Step | None) -> OptimiserView:
        opt = self.app.optimizer
        last = progress.last_told()
        told = last.told_event if last is not None else None
        sigma = float(told["sigma"]) if told else float(opt.sigma0)
        mean = list(told["mean"]) if told else list(opt.mean0)
        generation = None
        if current is not None and current.generation is not None:
            generation = current.generation
        elif progress.generations:
            generation = max(progress.generations)
        best = progress.best()
        first_today = next((s.generation for s in self.plan.steps if s.generation is not None),
                           None)
        view = OptimiserView(generation, self.generations, sigma, mean, None if best is None else {
            "stiffness": best["trained_stiffness"], "cost": best["cost"]["total"],
            "step": best["step"]})
        view.name = opt.name if opt.name not in ("cmaes", "cmaes_noise") else \
            f"{opt.name} ({opt.preset})"
        if told and told.get("recommended") not in (None, told["mean"]):
            view.recommended = list(told["recommended"])
        view.status = dict(told.get("status") or {}) if told else {}
        if generation is None:
            view.next_generation = first_today
        record = progress.generations.get(generation) if generation is not None else None
        if record is not None and generation is not None:
            costs = progress.generation_costs(generation)
            for c in record.candidates:
                index = int(c["index"])
                running = (self.running is not None and self.running.generation == generation
                           and self.running.trial == index + 1)
                status = "done" if index in costs else "running" if running else "pending"
                view.candidates.append(CandidateRow(index + 1, list(c["applied"]),
                                                    costs.get(index), status))
        return view

    def review_left_s(self) -> float | None:
        """Seconds until a trial under review is accepted on its own."""
        with self.lock:
            if self.review_deadline is None:
                return None
            return max(0.0, self.review_deadline - self._monotonic())

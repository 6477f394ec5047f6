"""One session: a participant's day, from checks through the engine to a safe end.

Order matters for "bad input touches no data": everything that can be refused (config,
day prerequisites, drift, lock) is checked before the first byte is written.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType

from omegaconf import OmegaConf

from hilo_protocol import __version__
from hilo_protocol.clock import Clock, SimulatedClock, WallClock
from hilo_protocol.config.build import build_controller, build_cost_weights, build_reference_path
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.drivers import create_driver, driver_class
from hilo_protocol.drivers.base import DeviceContext, DeviceLimits
from hilo_protocol.engine.drift import diff_settings, optimisation_settings
from hilo_protocol.engine.engine import Engine, EngineParts, Observer
from hilo_protocol.engine.operator import AutoOperator, Operator
from hilo_protocol.engine.optimizer_state import restore_optimizer, save_snapshot
from hilo_protocol.engine.plan import DayPlan, compile_day
from hilo_protocol.engine.progress import Progress, progress_from_events
from hilo_protocol.engine.trials_table import write_trials_csv
from hilo_protocol.errors import (
    EXIT_DEVICE_FAULT,
    EXIT_INTERRUPTED,
    DeviceFault,
    SessionInterrupted,
    UserError,
)
from hilo_protocol.optimizer import OptimizerSettings
from hilo_protocol.recording import Recorder, recording_path
from hilo_protocol.reference_path import ReferencePath
from hilo_protocol.seeds import derive_seed
from hilo_protocol.storage.atomic import atomic_write, critical_section
from hilo_protocol.storage.folder import ParticipantFolder
from hilo_protocol.storage.journal import Journal, read_journal
from hilo_protocol.storage.lock import ParticipantLock

log = logging.getLogger(__name__)


@dataclass
class Prepared:
    """What a session knows before it writes anything."""

    app: AppConfig
    folder: ParticipantFolder
    path: ReferencePath
    plan: DayPlan
    progress: Progress
    settings: dict[str, object]
    drift: list[str]


def optimizer_settings(app: AppConfig) -> OptimizerSettings:
    """The optimiser's settings from the config."""
    o = app.optimizer
    return OptimizerSettings(name=o.name, preset=o.preset, popsize=o.popsize, sigma0=o.sigma0,
                             mean0=tuple(o.mean0), lower=tuple(o.lower), upper=tuple(o.upper),
                             c_mean=o.c_mean, reevaluations=o.reevaluations,
                             startup_trials=o.startup_trials,
                             surrogate_after=o.surrogate_after)


def prepare(app: AppConfig) -> Prepared:
    """Check everything that can be refused, reading but never writing."""
    path = build_reference_path(app.path)
    driver_class(app.device.driver).check_profile(  # a bad device profile writes nothing
        dict(app.device.options), DeviceLimits.from_config(app.device.limits), app.realtime,
        app.device.rate_hz)
    folder = ParticipantFolder.of(app.data_dir, app.protocol.name, app.participant.id)
    progress = progress_from_events(read_journal(folder.journal).events)
    plan = compile_day(app.protocol, app.participant.id, app.day, app.optimizer.popsize)
    for earlier in range(1, app.day):
        if earlier not in progress.days_completed:
            raise UserError(
                f"day {app.day} cannot start for {app.participant.id}: day {earlier} is not "
                f"complete in {folder.root} — run day={earlier} first (it resumes where it "
                "stopped)")
    settings = json.loads(json.dumps(optimisation_settings(app, path)))
    drift: list[str] = []
    if progress.first_session is not None:
        drift = diff_settings(progress.first_session.get("settings", {}), settings)
        journaled_plan = progress.plans.get(app.day)
        if journaled_plan is not None and journaled_plan["steps"] != [s.id for s in plan.steps]:
            drift.append(f"plan of day {app.day}: steps differ from the journaled plan")
    if drift and not app.accept_config_change:
        lines = "\n  ".join(drift)
        raise UserError(
            f"the configuration changed since {app.participant.id}'s first session, which "
            f"changes the optimisation:\n  {lines}\nrerun with the original configuration, "
            "or add accept_config_change=true to continue anyway (it is journaled)")
    return Prepared(app, folder, path, plan, progress, settings, drift)


def _make_driver(app: AppConfig, path: ReferencePath, clock: Clock):
    context = DeviceContext(
        participant_id=app.participant.id, participant_seed=app.participant.seed,
        trained_leg=str(app.participant.trained_leg), reference_path=path,
        controller=build_controller(app),
        limits=DeviceLimits.from_config(app.device.limits),
        rate_hz=app.device.rate_hz, clock=clock, realtime=app.realtime,
        options=dict(app.device.options), participant_model=app.participant.model)
    return create_driver(app.device.driver, context)


@contextmanager
def _signals_raise() -> Iterator[None]:
    """Turn SIGINT and SIGTERM into :class:`SessionInterrupted` for the session's life."""
    def handler(signum: int, _frame: FrameType | None) -> None:
        raise SessionInterrupted(signal.Signals(signum).name)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _write_config_copy(prep: Prepared, session_number: int) -> str:
    name = f"d{prep.app.day}-session{session_number:02d}.yaml"
    text = OmegaConf.to_yaml(OmegaConf.structured(prep.app))
    atomic_write(prep.folder.sessions / name, text.encode())
    return f"sessions/{name}"


def _resume_bookkeeping(engine: Engine, prep: Prepared) -> None:
    """Journal what resume finds: the trial or break the last process left unfinished."""
    progress = engine.progress
    for step in prep.plan.steps:
        start = progress.pending_start(step.id)
        if start is not None and start["event"] == "trial_started":
            engine.emit("trial_aborted", step=step.id, day=step.day,
                        attempt=start.get("attempt", 1),
                        reason="the previous process ended during the trial")


def describe_resume(prep: Prepared) -> str:
    """One line on what this run will do, e.g. 'resuming day 2 at bout 3, trial 5 of 7'."""
    remaining = [s for s in prep.plan.steps if not prep.progress.is_done(s.id)]
    if prep.app.day in prep.progress.days_completed or not remaining:
        return f"day {prep.app.day} is already complete for {prep.app.participant.id}"
    if len(remaining) == len(prep.plan.steps):
        return f"starting day {prep.app.day} for {prep.app.participant.id}"
    step = remaining[0]
    where = step.id.split("/", 1)[1].replace("/", ", ")
    if step.trial is not None:
        where = f"bout {step.bout}, trial {step.trial} of {prep.app.optimizer.popsize}"
    return (f"resuming day {prep.app.day} at {where} "
            f"({len(prep.plan.steps) - len(remaining)} of {len(prep.plan.steps)} steps done)")


def study_days(app: AppConfig) -> list[int]:
    """The days a run of ``app`` covers, in order.

    ``day=N`` is ``[N]``. ``day=all`` is every day of the protocol the participant's
    journal does not show as complete (``[]`` when all are).
    """
    if isinstance(app.day, int):
        return [app.day]
    folder = ParticipantFolder.of(app.data_dir, app.protocol.name, app.participant.id)
    done = progress_from_events(read_journal(folder.journal).events).days_completed
    return [d for d in range(1, app.protocol.days + 1) if d not in done]


def run_session(app: AppConfig, observers: list[Observer] | None = None,
                operator: Operator | None = None) -> int:
    """Run (or resume) the configured day; return the process exit code."""
    prep = prepare(app)
    observers = list(observers or [])
    log.info(describe_resume(prep))
    if app.day in prep.progress.days_completed:
        return 0
    prep.folder.root.mkdir(parents=True, exist_ok=True)  # the lock file lives there
    with ParticipantLock(prep.folder.root) as lock, _signals_raise():
        # Checked again under the lock: another process (a duplicate job of a parallel
        # multirun, or a day=all run between two days) may have run this day meanwhile.
        prep = prepare(app)
        if app.day in prep.progress.days_completed:
            log.info(describe_resume(prep))
            return 0
        prep.folder.create(recordings=app.record)
        journal = Journal(prep.folder.journal)
        try:
            return _run_locked(prep, journal, observers, operator or AutoOperator(), lock)
        except SessionInterrupted as stop:  # while the session was being set up or closed
            with critical_section():
                journal.append("session_interrupted", day=app.day, reason=stop.signal_name)
            log.warning("stopped (%s) outside a step; rerun the same command to resume",
                        stop.signal_name)
            return EXIT_INTERRUPTED
        finally:
            journal.close()


def _run_locked(prep: Prepared, journal: Journal, observers: list[Observer],
                operator: Operator, lock: ParticipantLock) -> int:
    app = prep.app
    progress = progress_from_events(journal.events)
    clock: Clock = WallClock() if app.realtime else SimulatedClock()
    opt_seed = derive_seed("optimizer", app.protocol.name, app.participant.id)
    optimizer = restore_optimizer(optimizer_settings(app), opt_seed,
                                  prep.folder.optimizer_state, progress)
    driver = _make_driver(app, prep.path, clock)
    session_number = progress.sessions + 1
    recorder = None
    if app.record:  # record=false (rehearsals of many virtual participants): no MCAP file
        recorder = Recorder(recording_path(prep.folder.recordings, app.day, session_number),
                            config_yaml=OmegaConf.to_yaml(OmegaConf.structured(app)),
                            plan=prep.plan, participant=app.participant.id,
                            study=app.protocol.name, day=app.day, history=journal.events)
        observers = [*observers, recorder]
    parts = EngineParts(
        app=app, plan=prep.plan, weights=build_cost_weights(app), journal=journal,
        optimizer=optimizer, driver=driver,
        save_optimizer=lambda o: save_snapshot(prep.folder.optimizer_state, o),
        after_trial=lambda events: write_trials_csv(prep.folder.trials_csv, events),
        observers=observers, operator=operator, clock=clock)
    engine = Engine(parts)
    try:
        config_file = _write_config_copy(prep, session_number)
        engine.emit("session_started", day=app.day, resumed=progress.sessions > 0,
                    pid=os.getpid(), host=socket.gethostname(), version=__version__,
                    config_file=config_file, settings=prep.settings,
                    stale_lock=lock.previous_holder, message=describe_resume(prep))
        if prep.drift:
            engine.emit("config_change_accepted", changes=prep.drift)
        if app.day not in progress.plans:
            engine.emit("day_planned", day=app.day, steps=[s.id for s in prep.plan.steps],
                        validation_order=[[str(c) for c in r] for r in prep.plan.validation_order],
                        duration_s=prep.plan.duration_s)
        _resume_bookkeeping(engine, prep)
        driver.start_day(app.day, progress.device_state)
        engine.run()
        write_trials_csv(prep.folder.trials_csv, journal.events)
        engine.emit("session_ended", day=app.day, status="day_completed")
        return 0
    except SessionInterrupted as stop:
        with critical_section():
            _stop_safely(engine, driver, f"operator stop ({stop.signal_name})")
            engine.emit("session_interrupted", day=app.day, reason=stop.signal_name)
        log.warning("session stopped safely (%s); rerun the same command to resume",
                    stop.signal_name)
        return EXIT_INTERRUPTED
    except DeviceFault as fault:
        with critical_section():
            _stop_safely(engine, driver, f"device fault: {fault}")
            engine.emit("session_interrupted", day=app.day, reason=f"device fault: {fault}")
        log.error("device fault: %s — device in safe state; rerun to resume", fault)
        return EXIT_DEVICE_FAULT
    finally:
        try:
            driver.close()
        finally:
            if recorder is not None:
                recorder.close()


def _stop_safely(engine: Engine, driver: object, reason: str) -> None:
    """Safe state first, then journal the trial or break that was cut short."""
    try:
        driver.safe_state()  # type: ignore[attr-defined]
    finally:
        step = engine.current_step
        progress = engine.progress
        if step is not None and progress.pending_start(step.id) is not None:
            if step.is_trial:
                engine.emit("trial_aborted", step=step.id, day=step.day,
                            attempt=progress.pending_start(step.id).get("attempt", 1),
                            reason=reason)
            else:
                engine.emit("break_interrupted", step=step.id, day=step.day, reason=reason,
                            at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))

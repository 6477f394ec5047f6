"""One session: a participant's day, from checks through the engine to a safe end.

Order matters for "bad input touches no data": everything that can be refused (config,
day prerequisites, drift, lock, the device) is checked before the first byte of the
session is written (see :func:`run_session`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import signal
import socket
import time
import traceback
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from hilo_protocol import __version__
from hilo_protocol.clock import Clock, SimulatedClock, WallClock
from hilo_protocol.config.build import build_controller, build_cost_weights, build_reference_path
from hilo_protocol.config.load import config_yaml, plain_config
from hilo_protocol.config.path_file import PathFile, journaled_path_file, pin_path_file
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.day_plan import DayPlan, compile_day
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.drivers import create_driver, driver_class
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.engine.drift import diff_settings, optimisation_settings
from hilo_protocol.engine.engine import Engine, EngineParts
from hilo_protocol.engine.identity import check_journal_owner
from hilo_protocol.engine.observers import Observer, Subscriber
from hilo_protocol.engine.operator import AutoOperator, Operator
from hilo_protocol.engine.optimizer_state import (
    SnapshotOwner,
    restore_optimizer,
    save_snapshot,
)
from hilo_protocol.engine.progress import Progress, progress_from_events
from hilo_protocol.engine.trials_table import TrialsTable, render_trials_csv, write_trials_csv
from hilo_protocol.errors import (
    EXIT_DEVICE_FAULT,
    EXIT_INTERNAL_ERROR,
    EXIT_INTERRUPTED,
    EXIT_STORAGE_ERROR,
    STORAGE_HINT,
    DeviceFault,
    SessionInterrupted,
    StorageError,
    UserError,
    interruption_in,
    raise_pending_stop,
    request_stop,
    stop_handled,
    storage_errors,
)
from hilo_protocol.optimizer import Optimizer, OptimizerSettings
from hilo_protocol.recording import Recorder, recording_path
from hilo_protocol.recording.writer import pace_from_env
from hilo_protocol.reference_path import ReferencePath
from hilo_protocol.seeds import derive_seed
from hilo_protocol.storage import events as ev
from hilo_protocol.storage.atomic import atomic_write, critical_section
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.folder import ParticipantFolder, remove_made
from hilo_protocol.storage.journal import Event, Journal, check_events, read_journal
from hilo_protocol.storage.lock import ParticipantLock

if TYPE_CHECKING:
    from hilo_protocol.lsl import LslStreams

log = logging.getLogger(__name__)


def open_lsl_streams(app: AppConfig) -> LslStreams:
    """The session's LSL outlets (hilo_protocol.lsl; imported only when enabled)."""
    from hilo_protocol.lsl import open_streams

    return open_streams(app)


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
    path_file: PathFile | None = None  # the path CSV pinned for the participant's study

    @property
    def day(self) -> int:
        """The session's day (its plan's): ``app.day`` checked to be one day's number."""
        return self.plan.day


def optimizer_settings(app: AppConfig) -> OptimizerSettings:
    """The optimiser's settings from the config: every ``optimizer.*`` key, by name (the
    two dataclasses declare the same fields, ``tests/test_optimizer.py`` checks)."""
    return OptimizerSettings(**{f.name: getattr(app.optimizer, f.name)
                                for f in dataclasses.fields(OptimizerSettings)})


def session_day(app: AppConfig) -> int:
    """The session's day, a number. ``day=all`` is expanded into days before a session
    (:func:`study_days`; the command line runs them in turn): a session runs one day."""
    if not isinstance(app.day, int) or isinstance(app.day, bool):
        raise UserError(f"day: a session runs one day, a number between 1 and "
                        f"protocol.days={app.protocol.days} (got {app.day!r}; day=all is run "
                        "day by day: study_days)")
    return app.day


def prepare(app: AppConfig, check_earlier_days: bool = True) -> Prepared:
    """Check everything that can be refused, reading but never writing.

    A path CSV is the file the participant's journal pinned (:mod:`path_file`): the
    returned ``app`` names it by its absolute path. ``check_earlier_days=False``
    (``mode=plan``) lets a day be previewed before the days it needs are complete;
    :func:`incomplete_earlier_days` says which those are.
    """
    folder = ParticipantFolder.of(app.data_dir, app.protocol.name, app.participant.id)
    events = read_journal(folder.journal).events
    check_events(events, folder.journal)
    check_journal_owner(events, app.participant.id, app.protocol.name, folder.journal)
    path_file = pin_path_file(app.path, journaled_path_file(events), app.participant.id,
                              app.accept_config_change)
    if path_file is not None:
        app = dataclasses.replace(app, path=dataclasses.replace(app.path,
                                                                csv_file=path_file.file))
    path = build_reference_path(app.path)
    driver = driver_class(app.device.driver)
    driver.check_profile(  # a bad device profile writes nothing
        dict(app.device.options), DeviceLimits.from_config(app.device.limits), app.realtime,
        app.device.rate_hz)
    progress = progress_from_events(events)
    day = session_day(app)
    plan = compile_day(app.protocol, app.participant.id, day, app.optimizer.popsize)
    for earlier in range(1, day) if check_earlier_days else ():
        if earlier not in progress.days_completed:
            raise UserError(
                f"day {day} cannot start for {app.participant.id}: day {earlier} is not "
                f"complete in {folder.root} — run day={earlier} first (it resumes where it "
                "stopped)")
    settings = json.loads(json.dumps(optimisation_settings(app, path,
                                                           driver.outcome_options)))
    drift: list[str] = []
    if progress.first_session is not None:
        drift = diff_settings(progress.first_session.get("settings", {}), settings)
        journaled_plan = progress.plans.get(day)
        if journaled_plan is not None and journaled_plan["steps"] != [s.id for s in plan.steps]:
            drift.append(f"plan of day {day}: steps differ from the journaled plan")
    if drift and not app.accept_config_change:
        lines = "\n  ".join(drift)
        raise UserError(
            f"the configuration changed since {app.participant.id}'s first session, which "
            f"changes the optimisation:\n  {lines}\nrerun with the original configuration, "
            "or add accept_config_change=true to continue anyway (it is journaled)")
    return Prepared(app, folder, path, plan, progress, settings, drift, path_file)


def _make_driver(app: AppConfig, path: ReferencePath, clock: Clock) -> DeviceDriver:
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
    """Turn SIGINT and SIGTERM into :class:`SessionInterrupted` for the session's life.

    The stop is noted as well as raised (:func:`~hilo_protocol.errors.request_stop`): a
    raise that lands in a finaliser or in code that wraps it is raised again at the
    engine's next safe point.
    """
    def handler(signum: int, _frame: FrameType | None) -> None:
        raise request_stop(signal.Signals(signum).name)

    stop_handled()
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        stop_handled()


def _write_config_copy(prep: Prepared, session_number: int) -> str:
    name = f"d{prep.day}-session{session_number:02d}.yaml"
    text = config_yaml(prep.app)
    with storage_errors(prep.folder.sessions / name):
        atomic_write(prep.folder.sessions / name, text.encode())
    return f"sessions/{name}"


def _resume_bookkeeping(engine: Engine, prep: Prepared) -> None:
    """Journal what resume finds: the trial or break the last process left unfinished."""
    progress = engine.progress
    for step in prep.plan.steps:
        start = progress.pending_start(step.id)
        if start is not None and start["event"] == EventName.trial_started:
            engine.emit(ev.TrialAborted(step=step.id, day=step.day,
                                        attempt=start.get("attempt", 1),
                                        reason="the previous process ended during the trial"))


def incomplete_earlier_days(prep: Prepared) -> list[int]:
    """The days before ``prep``'s day that are not complete (a run is refused until they are)."""
    return [d for d in range(1, prep.day) if d not in prep.progress.days_completed]


def describe_resume(prep: Prepared) -> str:
    """One line on what this run will do, e.g. 'resuming day 2 at bout 3, trial 5 of 7'."""
    remaining = [s for s in prep.plan.steps if not prep.progress.is_done(s.id)]
    if prep.day in prep.progress.days_completed or not remaining:
        return f"day {prep.day} is already complete for {prep.app.participant.id}"
    if len(remaining) == len(prep.plan.steps):
        return f"starting day {prep.day} for {prep.app.participant.id}"
    step = remaining[0]
    where = step.id.split("/", 1)[1].replace("/", ", ")
    if step.trial is not None:
        where = f"bout {step.bout}, trial {step.trial} of {prep.app.optimizer.popsize}"
    return (f"resuming day {prep.day} at {where} "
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


def run_session(app: AppConfig, observers: Sequence[Observer | Subscriber] | None = None,
                operator: Operator | None = None) -> int:
    """Run (or resume) the configured day; return the process exit code.

    A start that is refused writes nothing: every check first (:func:`prepare`), then
    the participant's lock, the checks again under it, the optimiser restored from what
    is there and the device connected — and only then the journal and the session's
    files. A session refused under the lock (the device dead at start, a missing CAN
    interface) leaves the folder as it found it. The lock comes before the device, so a
    process refused as a duplicate never talks to a device another process is using.

    A data folder that cannot be written before the lock is held (read-only, no
    permission, a file in the way) raises :class:`StorageError`; once the session runs,
    a failing write stops it with the device in the safe state, everything durable kept,
    one error line and :data:`EXIT_STORAGE_ERROR`.
    """
    prep = prepare(app)
    if prep.day in prep.progress.days_completed:
        log.info(describe_resume(prep))
        return 0
    with _claimed(prep.folder) as claim, _signals_raise():
        session: Session | None = None
        try:
            try:
                session = _connect(app, claim.lock)
                raise_pending_stop()  # one whose raise was lost while connecting
            except Exception as exc:
                wrapped = interruption_in(exc)  # e.g. in an import the driver made
                if wrapped is None:
                    raise
                raise wrapped from exc
        except SessionInterrupted as stop:
            if session is not None:
                session.driver.close()
            stop_handled()
            log.warning("stopped (%s) before the session started; nothing written",
                        stop.signal_name)
            return EXIT_INTERRUPTED
        if session is None:
            return 0
        claim.wrote = True
        try:
            return session.open(observers or [], operator or AutoOperator())
        finally:
            session.driver.close()


@dataclass
class _Claim:
    """The participant's lock, and whether the session has written its files yet."""

    lock: ParticipantLock
    wrote: bool = False


@contextmanager
def _claimed(folder: ParticipantFolder) -> Iterator[_Claim]:
    """Hold the participant's lock; unless ``wrote`` is set, leave the folder as found."""
    made = folder.create_root()  # the lock file lives there
    lock = ParticipantLock(folder.root)
    try:
        lock.acquire()
    except BaseException:
        remove_made(made)
        raise
    claim = _Claim(lock)
    try:
        yield claim
    finally:
        lock.release(discard=not claim.wrote)
        if not claim.wrote:
            remove_made(made)


def _connect(app: AppConfig, lock: ParticipantLock) -> Session | None:
    """Under the lock: check again, restore the optimiser, connect the device, open the
    LSL outlets (``lsl.enabled``) and wait for their recorder (``lsl.wait_s``).

    None if the day is complete: another process (a duplicate job of a parallel multirun,
    or a day=all run between two days) may have run it meanwhile. Writes nothing.
    """
    prep = prepare(app)
    log.info(describe_resume(prep))  # only now: a refused duplicate says nothing of it
    if prep.day in prep.progress.days_completed:
        return None
    clock: Clock = WallClock() if app.realtime else SimulatedClock()
    owner = SnapshotOwner(app.participant.id, app.protocol.name,
                          derive_seed("optimizer", app.protocol.name, app.participant.id))
    restored = restore_optimizer(optimizer_settings(app), owner, prep.folder.optimizer_state,
                                 read_journal(prep.folder.journal).events)
    driver = _make_driver(app, prep.path, clock)  # a dead device: UserError
    session = Session(prep, driver, restored.optimizer, clock, lock, owner, restored.rejected)
    if app.lsl.enabled:  # its outlets, and the wait for their recorder (lsl.wait_s)
        try:
            session.lsl = open_lsl_streams(app)
        except BaseException:  # Ctrl-C while waiting: nothing written
            driver.close()
            raise
    return session


@dataclass
class Session:
    """A session whose device is connected: its files, journal, recording and engine."""

    prep: Prepared
    driver: DeviceDriver
    optimizer: Optimizer
    clock: Clock
    lock: ParticipantLock
    owner: SnapshotOwner
    #: Why the optimiser snapshot on disk was rejected (rebuilt from the journal), if it was.
    snapshot_rejected: str | None = None
    #: The session's LSL outlets (``lsl.enabled=true``), once open.
    lsl: LslStreams | None = None

    def open(self, observers: Sequence[Observer | Subscriber], operator: Operator) -> int:
        """Create the session's files and run it; the exit code."""
        if self.lsl is not None:  # told first; non-critical: detached on failure
            observers = [self.lsl, *observers]
        try:
            return self._open(observers, operator)
        finally:
            if self.lsl is not None:
                self.lsl.close()

    def _open(self, observers: Sequence[Observer | Subscriber], operator: Operator) -> int:
        app, day = self.prep.app, self.prep.day
        self.prep.folder.create(recordings=app.record)
        journal = Journal(self.prep.folder.journal)
        if self.lsl is not None:
            self.lsl.follow(journal)  # its markers take their events' own moments
        try:
            return self._record(journal, observers, operator)
        except SessionInterrupted as stop:  # while the session was being set up or closed
            stop_handled()
            with critical_section():
                journal.append_event(ev.SessionInterrupted(day=day, reason=stop.signal_name))
            log.warning("stopped (%s) outside a step; rerun the same command to resume",
                        stop.signal_name)
            return EXIT_INTERRUPTED
        except StorageError as error:  # before the engine ran, or writing the recording's end
            self.driver.safe_state()
            return _storage_stopped(error)
        finally:
            journal.close()

    def _record(self, journal: Journal, observers: Sequence[Observer | Subscriber],
                operator: Operator) -> int:
        """Open the session's recording (``record=true``) around :meth:`_run`."""
        app, prep = self.prep.app, self.prep
        session_number = progress_from_events(journal.events).sessions + 1
        if not app.record:  # rehearsals of many virtual participants: no MCAP file
            return self._run(journal, observers, operator, session_number)
        recorder = Recorder(recording_path(prep.folder.recordings, prep.plan.day, session_number),
                            config_yaml=config_yaml(app), config=plain_config(app),
                            plan=prep.plan, participant=app.participant.id,
                            study=app.protocol.name, day=prep.plan.day, history=journal.events,
                            pace_s=pace_from_env())
        try:
            critical = Subscriber(recorder, "recorder", critical=True)  # observers.py
            code = self._run(journal, [*observers, critical], operator, session_number)
        except BaseException:
            with contextlib.suppress(StorageError):  # the error on its way out says it
                recorder.close()
            raise
        recorder.close()  # a StorageError: the recording's summary could not be written
        return code

    def _run(self, journal: Journal, observers: Sequence[Observer | Subscriber], operator: Operator,
             session_number: int) -> int:
        prep, driver = self.prep, self.driver
        app, day = prep.app, prep.day
        progress = progress_from_events(journal.events)
        state, table = prep.folder.optimizer_state, prep.folder.trials_csv

        def save_optimizer(optimizer: Optimizer) -> None:
            with storage_errors(state):
                save_snapshot(state, optimizer, self.owner, journal.events)

        rows = TrialsTable()

        def after_trial(events: list[Event]) -> None:
            with storage_errors(table):
                rows.write(table, events)

        engine = Engine(EngineParts(
            app=app, plan=prep.plan, weights=build_cost_weights(app), journal=journal,
            optimizer=self.optimizer, driver=driver, save_optimizer=save_optimizer,
            after_trial=after_trial, observers=observers, operator=operator,
            clock=self.clock))
        try:
            config_file = _write_config_copy(prep, session_number)
            engine.emit(ev.SessionStarted(
                day=day, resumed=progress.sessions > 0, pid=os.getpid(),
                host=socket.gethostname(), version=__version__, config_file=config_file,
                settings=prep.settings, stale_lock=self.lock.previous_holder,
                message=describe_resume(prep),
                path_file=prep.path_file.journal() if prep.path_file else None))
            for notice in getattr(driver, "take_notices", list)():
                engine.emit(notice)  # e.g. realtime_refused, once
            if self.lsl is not None:  # how the markers' LSL times map onto the journal's
                engine.emit(ev.LslClockMapped(day=day, **self.lsl.clock_mapping()))
            if self.snapshot_rejected is not None:
                engine.emit(ev.OptimizerStateRejected(reason=self.snapshot_rejected))
            if prep.drift:
                engine.emit(ev.ConfigChangeAccepted(changes=prep.drift))
            if day not in progress.plans:
                engine.emit(ev.DayPlanned(
                    day=day, steps=[s.id for s in prep.plan.steps],
                    validation_order=[[str(c) for c in r] for r in prep.plan.validation_order],
                    duration_s=prep.plan.duration_s))
            _resume_bookkeeping(engine, prep)
            _catch_up_trials_csv(table, journal.events)
            driver.start_day(prep.plan.day, progress.device_state)
            engine.run()
            after_trial(journal.events)
            if self.lsl is not None:  # again at the end: the two clocks' drift over the day
                engine.emit(ev.LslClockMapped(day=day, **self.lsl.clock_mapping()))
            engine.emit(ev.SessionEnded(day=day, status=EventName.day_completed.value))
            return 0
        except SessionInterrupted as stop:
            return self._interrupted(engine, driver, stop)
        except DeviceFault as fault:
            with critical_section():
                _stop_safely(engine, driver, f"device fault: {fault}")
                engine.emit(ev.SessionInterrupted(day=day, reason=f"device fault: {fault}"))
            log.error("device fault: %s — device in safe state; rerun to resume", fault)
            return EXIT_DEVICE_FAULT
        except StorageError as error:
            with critical_section(), contextlib.suppress(StorageError):
                # journaled if the journal still takes it; else the resume finds the
                # trial unfinished and journals it then
                _stop_safely(engine, driver, f"storage: {error}")
                engine.emit(ev.SessionInterrupted(day=day, reason=f"storage: {error}"))
            return _storage_stopped(error)
        except Exception as bug:  # a bug of ours: safe state, journaled, one line, resumable
            wrapped = interruption_in(bug)  # or a stop that arrived where it was wrapped
            if wrapped is not None:
                return self._interrupted(engine, driver, wrapped)
            return self._internal_error(engine, driver, bug, session_number)

    def _interrupted(self, engine: Engine, driver: DeviceDriver, stop: SessionInterrupted) -> int:
        """Ctrl-C, SIGTERM or the operator's stop: the device to its safe state, the cut
        short trial and ``session_interrupted`` journaled; :data:`EXIT_INTERRUPTED`."""
        stop_handled()
        with critical_section():
            _stop_safely(engine, driver, f"operator stop ({stop.signal_name})")
            engine.emit(ev.SessionInterrupted(day=self.prep.day, reason=stop.signal_name))
        log.warning("session stopped safely (%s); rerun the same command to resume",
                    stop.signal_name)
        return EXIT_INTERRUPTED

    def _internal_error(self, engine: Engine, driver: DeviceDriver, bug: Exception,
                        session_number: int) -> int:
        """An unexpected exception in the session: the device to its safe state, the cut
        short trial and ``session_interrupted`` journaled, the traceback saved beside the
        session's config copy, one line for the operator; :data:`EXIT_INTERNAL_ERROR`."""
        day = self.prep.day
        what = f"{type(bug).__name__}: {bug}"
        name = f"d{day}-session{session_number:02d}-error.txt"
        saved: str | None = f"sessions/{name}"
        try:
            atomic_write(self.prep.folder.sessions / name,
                         "".join(traceback.format_exception(bug)).encode())
        except Exception:  # the folder itself may be the trouble: the log has it then
            saved = None
            log.debug("internal error", exc_info=bug)
        with critical_section(), contextlib.suppress(StorageError):
            _stop_safely(engine, driver, f"internal error: {what}")
            engine.emit(ev.SessionInterrupted(day=day, reason=f"internal error: {what}",
                                              traceback_file=saved))
        where = f"the traceback is in {self.prep.folder.root / saved}" if saved else \
            "the traceback could not be saved"
        log.error("internal error (a bug in hilo-protocol, not your input): %s — device in "
                  "safe state, nothing journaled is lost; %s; rerun the same command to "
                  "resume, and please report it", what, where)
        return EXIT_INTERNAL_ERROR


def _storage_stopped(error: StorageError) -> int:
    """The one line of a session stopped by its data folder; :data:`EXIT_STORAGE_ERROR`."""
    log.error("storage error: %s — device in safe state, nothing journaled is lost; %s",
              error, STORAGE_HINT)
    return EXIT_STORAGE_ERROR


def _catch_up_trials_csv(path: Path, events: list[Event]) -> None:
    """Rewrite ``trials.csv`` if it lags the journal (its last write failed)."""
    if not any(e["event"] == EventName.trial_completed for e in events):
        return
    with storage_errors(path):
        if not path.exists() or path.read_bytes() != render_trials_csv(events):
            write_trials_csv(path, events)


def _stop_safely(engine: Engine, driver: object, reason: str) -> None:
    """Safe state first, then journal the trial or break that was cut short."""
    try:
        driver.safe_state()  # type: ignore[attr-defined]
    finally:
        step = engine.current_step
        progress = engine.progress
        pending = progress.pending_start(step.id) if step is not None else None
        if step is not None and pending is not None:
            if step.is_trial:
                engine.emit(ev.TrialAborted(step=step.id, day=step.day,
                                            attempt=pending.get("attempt", 1), reason=reason))
            else:
                engine.emit(ev.BreakInterrupted(step=step.id, day=step.day, reason=reason,
                                                at=time.strftime("%Y-%m-%dT%H:%M:%S%z")))

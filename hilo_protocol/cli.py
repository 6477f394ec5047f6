"""``hilo-protocol``: the command line, a Hydra app.

    hilo-protocol +participant=S1 day=1            # run or resume day 1 on the simulator
    hilo-protocol +participant=S3 day=2 mode=plan  # print the day's plan, touch nothing
    hilo-protocol +participant=S1 protocol=quick device=sim data_dir=/data/lab
    hilo-protocol +participant=S1 day=all          # every day in order, resuming what is done
    hilo-protocol --multirun hydra/launcher=joblib +participant=virtual \
        'participant.seed=range(1,51)' day=all     # 50 virtual people on every local core

A user's mistake prints one line and exits with code 2, before any data is touched; a
data folder that cannot be written (full, read-only, no permission) prints one line
naming the path and the cause and exits with code 4 (resumable once it is fixed).
``console=auto`` (the default) shows the live console (``hilo_protocol.console``) when
stdin and stdout are terminals and plain log lines otherwise; ``console=rich`` and
``console=plain`` force one (see docs/console.md). ``feedback.enabled=true`` serves the
participant's live feedback page for the session (see docs/feedback.md).

In a multirun (``--multirun``, docs/scale-out.md) every job is one participant: it logs
plain lines naming the participant, keeps its log in its sweep folder, and a failed job
does not stop the others; at the end :class:`MultirunReport` lists the failed jobs and
the process exits with the largest exit code of any job.
"""

from __future__ import annotations

import contextlib
import dataclasses
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from hilo_protocol.cli_help import usage, version_line, wants_help, wants_version
from hilo_protocol.config.fast_yaml import skip_mode_probe, use_libyaml
from hilo_protocol.console_plain import (
    PlainConsole,
    PlainOperator,
    print_summary_lines,
    setup_logging,
)
from hilo_protocol.errors import (
    EXIT_DEVICE_FAULT,
    EXIT_INTERRUPTED,
    EXIT_STORAGE_ERROR,
    EXIT_USER_ERROR,
    STORAGE_HINT,
    StorageError,
    UserError,
)
from hilo_protocol.extras import require_extra
from hilo_protocol.resources import conf_dir, devices_dir, protocols_dir
from hilo_protocol.storage.lock import ParticipantLocked

if TYPE_CHECKING:
    from hilo_protocol.config.schema import AppConfig
    from hilo_protocol.engine.observers import Observer

log = logging.getLogger("hilo_protocol")

#: Pid of the process that ran :func:`main`: a multirun job elsewhere is a launcher's worker.
_MAIN_PID: int | None = None
#: The multirun's exit code, set by :class:`MultirunReport` when the sweep ends.
_MULTIRUN_EXIT = 0
#: What each multirun job leaves in its sweep folder (``<sweep dir>/<job number>/``).
JOB_LOG = "hilo-protocol.log"
JOB_RESULT = "result.json"
#: Left in the sweep folder by Ctrl-C (SIGINT/SIGTERM) of a multirun: no job starts after it.
STOP_FILE = "stopped"
#: A stop signal this process received outside a session (a worker between two days).
_STOP_SIGNALLED = threading.Event()


def available_participants() -> list[str]:
    """Participant ids in every config source of this run (shipped and --config-dir)."""
    try:
        sources = HydraConfig.get().runtime.config_sources
    except ValueError:
        sources = []
    folders = [Path(s.path) for s in sources if s.schema == "file"] + [conf_dir()]
    return group_options("participant", folders)


def choose_console(setting: str, stdin: IO[str] | None = None,
                   stdout: IO[str] | None = None) -> str:
    """``rich`` or ``plain`` for ``console=setting``.

    ``auto`` is rich only when both stdin and stdout are terminals (and ``TERM`` is not
    ``dumb``): piped output, CI and redirected input get plain lines that never wait.
    """
    if setting in ("rich", "plain"):
        return setting
    stdin = sys.stdin if stdin is None else stdin
    stdout = sys.stdout if stdout is None else stdout

    def tty(stream: IO[str] | None) -> bool:
        try:
            return stream is not None and stream.isatty()
        except (ValueError, OSError):
            return False

    if os.environ.get("TERM") == "dumb":
        return "plain"
    return "rich" if tty(stdin) and tty(stdout) else "plain"


def in_multirun() -> bool:
    """Whether this is a job of a Hydra multirun (``--multirun``)."""
    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # no Hydra config: called outside a Hydra app
        return False


def in_worker() -> bool:
    """Whether this is a multirun job run by a launcher's worker (joblib, submitit, ...).

    Only the basic launcher runs jobs in the process that started the sweep; a worker has
    no terminal of its own and shares its output with the other jobs.
    """
    return in_multirun() and os.getpid() != _MAIN_PID


def _run_plain(app: AppConfig, observers: list[Observer] | None = None) -> int:
    from hilo_protocol.console.summary import day_summary
    from hilo_protocol.engine.session import run_session, session_day
    from hilo_protocol.storage.folder import ParticipantFolder
    from hilo_protocol.storage.journal import read_journal

    code = run_session(app, observers=[PlainConsole(), *(observers or [])],
                       operator=PlainOperator())
    folder = ParticipantFolder.of(app.data_dir, app.protocol.name, app.participant.id)
    events = read_journal(folder.journal).events
    if events:
        print_summary_lines(day_summary(events, app.protocol.name, app.participant.id,
                                        session_day(app), folder.root).lines())
    return code


def _console_for(app: AppConfig) -> str:
    if not in_worker():
        return choose_console(app.console)
    if app.console == "rich":
        log.warning("console=rich is not possible in a launcher's worker (no terminal of "
                    "its own); logging plain lines")
    return "plain"


def _run_day(app: AppConfig, console: str) -> int:
    if app.mode == "plan":
        from hilo_protocol.planview import print_plan

        print_plan(app, rich=console == "rich", force_terminal=app.console == "rich")
        return 0
    feedback: contextlib.AbstractContextManager[list[Observer]] = contextlib.nullcontext([])
    if app.feedback.enabled:  # the participant's page (imported only then)
        from hilo_protocol.web import feedback_for

        feedback = feedback_for(app)
    with feedback as observers:
        if console == "rich":
            from hilo_protocol.console.live import run_live

            return run_live(app, force_terminal=app.console == "rich", observers=observers)
        return _run_plain(app, observers)


def check_extras(app: AppConfig) -> None:
    """Raise :class:`MissingExtra` if the run needs an optional part of the install."""
    needs = _OPTIMIZER_EXTRAS.get(app.optimizer.name)
    if needs is not None:
        require_extra(needs[0], f"optimizer={app.optimizer.name}", modules=needs[1])
    if app.lsl.enabled and app.mode == "run":
        require_extra("lsl", "lsl.enabled=true")


#: Optimisers that need an extra: name → (extra, modules).
_OPTIMIZER_EXTRAS = {"tpe": ("rehearse", ("optuna",))}
#: Hydra launchers that need an extra (``hydra/launcher=NAME``): name → extra.
_LAUNCHER_EXTRAS = {"slurm": "slurm", "submitit_slurm": "slurm", "submitit_local": "slurm"}


def _task(cfg: DictConfig) -> int:
    from hilo_protocol.config.load import validate
    from hilo_protocol.engine.session import study_days

    app = validate(cfg, available_participants())
    check_extras(app)
    console = _console_for(app)
    days = study_days(app)
    if app.day == "all":
        last = app.protocol.days
        if days:
            log.info("day=all for %s: %s %s of %d to run", app.participant.id,
                     "day" if len(days) == 1 else "days", ", ".join(map(str, days)), last)
        else:  # the last day's run says so, prints its summary and touches nothing
            log.info("day=all for %s: all %d days are complete", app.participant.id, last)
            days = [last]
    if app.mode == "plan":  # what a run would do now: the next day's plan
        code = _run_day(dataclasses.replace(app, day=days[0]), console)
        for later in days[1:]:
            print(f"then day {later} (its plan: mode=plan day={later}, once day {later - 1} "
                  "is complete)")
        return code
    for day in days:  # day=all: each day in turn; day N is the plain day=N run
        if in_multirun() and _stop_requested():
            log.warning("the multirun was stopped: day %d of %s not started (rerun the same "
                        "command to resume)", day, app.participant.id)
            return EXIT_INTERRUPTED
        code = _run_day(dataclasses.replace(app, day=day), console)
        if code:
            return code
    return 0


def _sweep_dir() -> Path:
    return Path(str(HydraConfig.get().sweep.dir))


def _stop_requested() -> bool:
    """Whether the multirun was stopped (Ctrl-C): jobs and days not begun must not begin."""
    return _STOP_SIGNALLED.is_set() or (_sweep_dir() / STOP_FILE).exists()


def _on_signal_in_worker(signum: int, _frame: object) -> None:
    # Outside a session (its own handler stops it safely): remember it, start nothing more.
    _STOP_SIGNALLED.set()


def _catch_stop_signals(handler: Any) -> dict[int, Any]:
    """Install ``handler`` for SIGINT and SIGTERM (main thread only); the previous ones."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


def _job_label(cfg: DictConfig) -> str:
    """The participant a multirun job runs (its job number if the config cannot say)."""
    try:
        pid = OmegaConf.select(cfg, "participant.id", default=None)
    except Exception:  # an unresolvable interpolation: validate() reports it
        pid = None
    return str(pid) if pid else f"job {HydraConfig.get().job.num}"


def _job_logging(label: str, job_dir: Path) -> logging.Handler:
    """Name the participant on every log line; keep the job's log in its sweep folder."""
    label = label.replace("%", "%%")
    logger = logging.getLogger("hilo_protocol")
    for handler in logger.handlers:
        handler.setFormatter(logging.Formatter(
            f"%(asctime)s %(levelname)-7s [{label}] %(message)s", datefmt="%H:%M:%S"))
    file = logging.FileHandler(job_dir / JOB_LOG, encoding="utf-8")
    file.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s"))
    logger.addHandler(file)
    return file


def _close_log_handlers() -> None:
    for handler in logging.getLogger("hilo_protocol").handlers:
        handler.close()


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> int:
    _close_log_handlers()  # a previous job's (basic launcher: the same process)
    setup_logging()
    if not in_multirun():
        try:
            code = _task(cfg)
        except UserError as exc:
            print(f"hilo-protocol: error: {exc}", file=sys.stderr)
            code = EXIT_USER_ERROR
        except StorageError as exc:
            print(f"hilo-protocol: storage error: {exc} — {STORAGE_HINT}", file=sys.stderr)
            code = EXIT_STORAGE_ERROR
        if code:
            sys.exit(code)
        return 0
    # A multirun job: report, never exit, so a failed job does not stop the others.
    label, job_dir = _job_label(cfg), Path(HydraConfig.get().runtime.output_dir)
    file_log = _job_logging(label, job_dir)
    previous = _catch_stop_signals(_on_signal_in_worker) if in_worker() else {}
    error = None
    try:
        code = _task(cfg)
    except UserError as exc:
        error, code = str(exc), EXIT_USER_ERROR
        if isinstance(exc, ParticipantLocked):
            error += " (is this participant twice in the sweep?)"
        log.error("error: %s", error)
    except StorageError as exc:
        error, code = f"storage error: {exc}", EXIT_STORAGE_ERROR
        log.error("%s — %s", error, STORAGE_HINT)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        logging.getLogger("hilo_protocol").removeHandler(file_log)
        file_log.close()
    result = {"job": HydraConfig.get().job.num, "participant": label, "exit_code": code,
              "error": error, "overrides": list(HydraConfig.get().overrides.task)}
    (job_dir / JOB_RESULT).write_text(json.dumps(result, indent=1) + "\n")
    if code == EXIT_INTERRUPTED and not in_worker():
        sys.exit(code)  # Ctrl-C stops the whole sequential sweep, as for a single run
    return code


_REASONS = {EXIT_INTERRUPTED: "stopped safely (resumable: rerun the same command)",
            EXIT_DEVICE_FAULT: "device fault, safe state reached (resumable)",
            EXIT_STORAGE_ERROR: "storage error, safe state reached (resumable once the "
                                "data folder is fixed; see the job's log)"}


#: The sweep-starting process's own SIGINT/SIGTERM handlers, while a multirun runs.
_MAIN_HANDLERS: dict[int, Any] = {}


def _stop_multirun(sweep: Path) -> Any:
    """The sweep-starting process's handler of Ctrl-C (and SIGTERM) during a multirun.

    The first signal lets the running jobs stop safely (each gets the terminal's Ctrl-C
    itself and journals it) and leaves :data:`STOP_FILE` so no further job or day starts;
    the launcher is not interrupted, so the jobs' results still come back. A second one
    stops at once (the launcher ends its workers; resumable like a power cut).
    """
    def handler(signum: int, _frame: object) -> None:
        if (sweep / STOP_FILE).exists():
            raise KeyboardInterrupt
        sweep.mkdir(parents=True, exist_ok=True)
        (sweep / STOP_FILE).write_text(f"{signal.Signals(signum).name} at "
                                       f"{time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n")
        print(f"hilo-protocol: {signal.Signals(signum).name}: running participants stop "
              "safely, no new ones start (again to stop at once)", file=sys.stderr)
    return handler


def _on_slurm(config: DictConfig) -> bool:
    """Whether the multirun's launcher is hydra-submitit-launcher's SLURM launcher."""
    target = OmegaConf.select(config, "hydra.launcher._target_", default="")
    return str(target).endswith("SlurmLauncher")


class MultirunReport(Callback):
    """Hydra callback (``hydra.callbacks`` in conf/config.yaml): the multirun's outcome.

    While the sweep runs, Ctrl-C stops it safely (:func:`_stop_multirun`). When it ends,
    it reads every job's ``result.json``, prints one line per failed job and sets the
    exit code of the whole run: 0 if every job succeeded, else the largest exit code of
    any job (130 stopped > 4 storage > 3 device fault > 2 mistake).
    """

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Clear what a previous sweep left in the same sweep folder; catch Ctrl-C.

        On SLURM (hydra/launcher=slurm), set submitit up for the cluster first: a
        cluster without accounting is followed with squeue (hilo_protocol.slurm_watch),
        and a job lost without a result is a failed job (hilo_protocol.slurm_lost).
        """
        sweep = Path(str(config.hydra.sweep.dir))
        if _on_slurm(config):
            from hilo_protocol import slurm_lost, slurm_watch

            slurm_watch.install()
            slurm_lost.install(sweep)
        for old in [*sweep.glob(f"*/{JOB_RESULT}"), sweep / STOP_FILE]:
            old.unlink(missing_ok=True)
        _MAIN_HANDLERS.update(_catch_stop_signals(_stop_multirun(sweep)))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        """Summarise the jobs on stderr and set the exit code."""
        global _MULTIRUN_EXIT
        if _on_slurm(config):
            from hilo_protocol import slurm_lost

            slurm_lost.uninstall()
        for signum, handler in _MAIN_HANDLERS.items():
            signal.signal(signum, handler)
        _MAIN_HANDLERS.clear()
        sweep = Path(str(config.hydra.sweep.dir))
        results = []
        for file in sweep.glob(f"*/{JOB_RESULT}"):
            try:
                results.append(json.loads(file.read_text()))
            except (OSError, ValueError):
                results.append({"job": file.parent.name, "exit_code": 1, "overrides": [],
                                "error": f"unreadable {file}"})
        results.sort(key=lambda r: str(r["job"]).zfill(9))
        failed = [r for r in results if r["exit_code"]]
        where = f"sweep folder {sweep} (a log per job)"
        if not failed:
            print(f"hilo-protocol: {len(results)} job{'s' * (len(results) != 1)} done; "
                  f"{where}", file=sys.stderr)
            return
        print(f"hilo-protocol: {len(failed)} of {len(results)} job"
              f"{'s' * (len(results) != 1)} failed; {where}:",
              file=sys.stderr)
        for r in failed:
            reason = r.get("error") or _REASONS.get(r["exit_code"], "failed")
            print(f"  #{r['job']} {' '.join(r.get('overrides', []))}: exit {r['exit_code']}: "
                  f"{reason}", file=sys.stderr)
        _MULTIRUN_EXIT = max(int(r["exit_code"]) for r in failed)


def _config_dirs(argv: list[str]) -> list[Path]:
    """Folders given with ``--config-dir``/``-cd`` (Hydra's own flag) on the command line."""
    dirs = [conf_dir()]
    for i, arg in enumerate(argv):
        if arg in ("--config-dir", "-cd") and i + 1 < len(argv):
            dirs.append(Path(argv[i + 1]))
        elif arg.startswith("--config-dir="):
            dirs.append(Path(arg.split("=", 1)[1]))
    return dirs


def preflight(argv: list[str]) -> list[str]:
    """Check every YAML file Hydra may compose parses, so a typo is one line, not a trace.

    Returns ``argv`` with overrides of schema keys made robust (see :func:`schema_overrides`).
    """
    from hilo_protocol.config.load import read_yaml, register_shipped_groups
    from hilo_protocol.config.study import (
        register_lab_groups,
        study_overrides,
        with_study_overrides,
    )

    folders = _config_dirs(argv)
    for folder in folders:
        if not folder.is_dir():
            raise UserError(f"--config-dir {folder}: no such folder")
        for file in sorted(folder.rglob("*.yaml")):
            read_yaml(file)
    register_shipped_groups()
    register_lab_groups(folders[1:])
    _check_participant_plus(argv)
    # the study file's own defaults and overrides, as if typed first (the command line wins)
    argv = with_study_overrides(argv, study_overrides(argv, folders, check=schema_overrides))
    _check_group_choices(argv, folders)
    return schema_overrides(argv)


def schema_overrides(argv: list[str]) -> list[str]:
    """Check ``group.key=value`` overrides against the schema; let absent keys be set.

    A key the schema does not know (``optimizer.foo=1``) is a one-line error listing the
    keys it does know. A known key the chosen file does not list (``surrogate_after``
    with ``optimizer=paper``) would make Hydra refuse the override; it is passed on as
    ``++key=value`` (set or add), which means the same for keys the file lists.
    """
    import typing
    from dataclasses import is_dataclass

    from hilo_protocol.config.schema import AppConfig

    out = []
    for arg in argv:
        key, sep, _value = arg.partition("=")
        parts = key.split(".")
        if not sep or arg.startswith(("+", "~", "-")) or len(parts) < 2 \
                or (parts[0] not in GROUPS and parts[0] not in SECTIONS):
            out.append(arg)
            continue
        node: Any = typing.get_type_hints(AppConfig)[parts[0]]
        for depth, name in enumerate(parts[1:], start=1):
            if not is_dataclass(node):
                break  # a dict (device.options) or list: anything goes
            hints = typing.get_type_hints(node)
            if name not in hints:
                where = ".".join(parts[:depth])
                raise UserError(f"unknown key {key} ({where} has: {', '.join(hints)})")
            node = hints[name]
        out.append(f"++{arg}")
    return out


#: Sections of conf/config.yaml that are not groups, checked against the schema like them.
SECTIONS = ("feedback", "lsl")
#: Config groups and where their options live besides the config folders.
GROUPS = {"participant": None, "path": None, "controller": None, "cost": None,
          "optimizer": None, "protocol": protocols_dir, "device": devices_dir}


def group_options(group: str, folders: list[Path]) -> list[str]:
    """Every option of ``group`` in the config folders (``<group>/`` and ``<group>s/``)
    and the shipped group folder."""
    from hilo_protocol.config.study import group_files

    return sorted(group_files(group, folders))


def hydra_group_options(group: str, folders: list[Path]) -> list[str] | None:
    """Options of one of Hydra's own groups (``hydra/launcher``, ``hydra/sweeper``, ...).

    As Hydra finds them: its own configs, its plugins' (joblib, submitit_local,
    submitit_slurm, ...) and files in ``<config folder>/hydra/<group>/`` (ours, e.g.
    ``hydra/launcher/slurm.yaml``, and a lab's ``--config-dir``). None if Hydra's
    internals cannot be asked: Hydra then checks the choice itself.
    """
    try:
        from hydra._internal.config_repository import ConfigRepository
        from hydra._internal.utils import create_config_search_path
        from hydra.core.object_type import ObjectType

        search = create_config_search_path(str(folders[0]))
        for folder in folders[1:]:
            search.append("command-line", f"file://{folder.absolute()}")
        return ConfigRepository(config_search_path=search).get_group_options(
            group, ObjectType.CONFIG)
    except Exception:  # another Hydra version: leave the check to Hydra
        return None


def _check_participant_plus(argv: list[str]) -> None:
    """``participant=S2`` (no ``+``: the group has no default) is a one-line hint."""
    for arg in argv:
        if arg.startswith("participant="):
            raise UserError(f"{arg}: write +{arg} (with a '+': no participant is chosen by "
                            "default)")


def _check_group_choices(argv: list[str], folders: list[Path]) -> None:
    for arg in argv:
        key, sep, value = arg.lstrip("+~").partition("=")
        if not sep or arg.startswith("~") or "," in value:
            continue
        if key == "hydra/launcher" and value in _LAUNCHER_EXTRAS:
            require_extra(_LAUNCHER_EXTRAS[value], f"{key}={value}")
        if key.startswith("hydra/"):
            options = hydra_group_options(key, folders)
            if options is not None and value not in options:
                raise UserError(f"unknown {key} {value!r} (available: {', '.join(options)})")
            continue
        if key not in GROUPS:
            continue
        options = group_options(key, folders)
        if value not in options:
            from hilo_protocol.config.study import searched_folders

            raise UserError(f"unknown {key} {value!r} (available: {', '.join(options)}; "
                            f"searched {searched_folders(key, folders[1:])})")


def main() -> None:
    """Console-script entry point."""
    global _MAIN_PID
    _MAIN_PID = os.getpid()
    # ``kill -USR1 <pid>``: every thread's stack to stderr, the process goes on — what a
    # session that does not stop is doing (docs/data-layout.md, "When the session is asked
    # to stop")
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    argv = sys.argv[1:]
    if wants_version(argv):
        print(version_line())
        sys.exit(0)
    if wants_help(argv):  # ours first, Hydra's (every group and key) after
        try:
            print(usage(_config_dirs(argv)), flush=True)
        except BrokenPipeError:  # hilo-protocol --help | head
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(0)
        sys.argv.append("hydra.help.app_name=hilo-protocol")
    use_libyaml()  # the same configs, parsed in C (config/fast_yaml.py)
    try:
        sys.argv[1:] = preflight(sys.argv[1:])
    except UserError as exc:
        print(f"hilo-protocol: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    skip_mode_probe(sys.argv[1:])  # composed once, not twice (config/fast_yaml.py)
    try:
        _hydra_main()
    except KeyboardInterrupt:  # a second Ctrl-C during a multirun
        print("hilo-protocol: stopped at once; rerun the same command to resume",
              file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except BrokenPipeError:  # the output went to a pager or head that has quit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
    if _MULTIRUN_EXIT:
        sys.exit(_MULTIRUN_EXIT)


if __name__ == "__main__":
    main()

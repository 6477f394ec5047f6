"""``hilo-protocol --help`` and ``--version``: a lab's usage first, Hydra's help after.

Hydra's own help (every config group and key) is long; a lab needs the handful of keys
it types every day, examples and the exit codes. :func:`usage` is that page, printed
before Hydra's; :func:`version_line` is this package's version (not Hydra's).
"""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path

from hilo_protocol import errors

#: The distribution name in the package metadata.
DISTRIBUTION = "hilo-protocol"


def package_version() -> str:
    """This package's version, from the installed metadata (``unknown`` if not installed)."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "unknown"


def version_line() -> str:
    """What ``hilo-protocol --version`` prints."""
    try:
        hydra = metadata.version("hydra-core")
    except metadata.PackageNotFoundError:
        hydra = "?"
    return (f"{DISTRIBUTION} {package_version()} (Hydra {hydra}, "
            f"Python {platform.python_version()})")


def wants_help(argv: list[str]) -> bool:
    """Whether the command line asks for the usage (``--help`` or ``-h``)."""
    return any(arg in ("--help", "-h") for arg in argv)


def wants_version(argv: list[str]) -> bool:
    """Whether the command line asks for the version (``--version``)."""
    return "--version" in argv


def exit_codes() -> str:
    """The exit codes and what each means, one per line (from :mod:`hilo_protocol.errors`)."""
    codes = [(0, "done"),
             (errors.EXIT_USER_ERROR, "a mistake in the input: one line says what; nothing "
                                      "was written"),
             (errors.EXIT_DEVICE_FAULT, "device fault: safe state reached; resumable (rerun "
                                        "the same command)")]
    storage = getattr(errors, "EXIT_STORAGE_ERROR", None)  # where the build has it
    if storage is not None:
        codes.append((storage, "the data folder cannot be written (full, read-only, no "
                               "permission); resumable once fixed"))
    codes.append((errors.EXIT_INTERNAL_ERROR, "internal error (a bug: please report it): "
                                              "safe state reached; resumable"))
    codes.append((errors.EXIT_INTERRUPTED, "stopped by Ctrl-C or SIGTERM; resumable (rerun "
                                           "the same command)"))
    return "\n".join(f"  {code:<4} {what}" for code, what in sorted(codes))


def _options(group: str, folders: list[Path]) -> str:
    from hilo_protocol.cli import group_options

    return ", ".join(group_options(group, folders)) or "none found"


def usage(folders: list[Path]) -> str:
    """The lab's usage page; ``folders`` are the config folders (shipped and --config-dir)."""
    return f"""\
usage: hilo-protocol +participant=ID [day=N|all] [mode=run|plan] [protocol=NAME]
                     [device=NAME] [KEY=VALUE ...] [--config-dir DIR] [--multirun]

Runs, or resumes, one day of a human-in-the-loop optimisation study. Rerunning the
same command after any stop continues where it stopped. Data go to
./data/<study>/<participant>/ (data_dir=DIR or HILO_DATA_DIR to change it).

The keys a lab types (no spaces around '='):
  +participant=ID     who walks; required, with the '+' ({_options("participant", folders)})
  day=N | day=all     the day to run (default 1); day N needs day N-1 complete
  mode=plan           print the day's plan and what a resume would do; writes nothing
  protocol=NAME       the study timeline ({_options("protocol", folders)})
  device=NAME         sim: a simulated participant (default); exo_h3: over CAN;
                      technaid_h3: the Technaid Exo-H3's own CAN protocol
                      ({_options("device", folders)})
  optimizer=NAME      {_options("optimizer", folders)}
  console=plain       plain log lines instead of the live console (auto, rich, plain)
  realtime=true       pace the simulator at wall-clock speed
  feedback.enabled=true   serve the participant's live feedback page
  lsl.enabled=true    every journal event as an LSL marker, for LabRecorder (docs/lsl.md)
  data_dir=DIR        where the data go (default ./data)
  --config-dir DIR    a lab's own folder: protocol/, participant/, device/, ...
  --multirun          one run per value: +participant=S1,S2 day=1,2
  GROUP.KEY=VALUE     any key of Hydra's help below, e.g. cost.w_tracking=2

Examples:
  hilo-protocol +participant=S1 day=1                 # run, or resume, day 1
  hilo-protocol +participant=S1 day=2                 # day 2 continues day 1's optimiser
  hilo-protocol +participant=S3 day=2 mode=plan       # day 2's plan; touches nothing
  hilo-protocol +participant=S1 protocol=quick        # the short rehearsal timeline
  hilo-protocol --config-dir mylab protocol=stroke-pilot +participant=P01 day=1

Exit codes:
{exit_codes()}

--version prints the version. Documentation: docs/config.md, docs/writing-a-study.md.
Every config group and key (Hydra's help) follows.
"""

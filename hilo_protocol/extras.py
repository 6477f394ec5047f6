"""The optional parts of the install (pyproject's extras) and one clear line when one is missing.

The base install runs a study (``hilo-protocol``, the simulator and the CAN driver,
Hydra's joblib launcher). The rest is opt-in:

    pip install "hilo-protocol[analysis]"   # hilo-analyse: figures and statistics
    pip install "hilo-protocol[rehearse]"   # hilo-rehearse and optimizer=tpe (Optuna)
    pip install "hilo-protocol[slurm]"      # hydra/launcher=slurm (submitit)
    pip install "hilo-protocol[lsl]"        # lsl.enabled=true: Lab Streaming Layer (pylsl)

A command whose extra is missing raises :class:`MissingExtra` (a :class:`UserError`):
the CLIs print its one line and exit with code 2, before anything is written.
"""

from __future__ import annotations

import importlib

from hilo_protocol.errors import UserError

#: Each extra and the modules that must import for it (its packages' import names).
EXTRAS: dict[str, tuple[str, ...]] = {
    "analysis": ("pandas", "matplotlib", "scipy", "pingouin"),
    "rehearse": ("scipy", "optuna"),
    "slurm": ("hydra_plugins.hydra_submitit_launcher",),
    "lsl": ("pylsl",),
}


#: The pip package of an import name, where they differ.
_PACKAGES = {"hydra_plugins.hydra_submitit_launcher": "hydra-submitit-launcher"}


class MissingExtra(UserError):
    """A command needs an optional part of the install that is not there."""


def install_hint(extra: str) -> str:
    """The command that installs ``extra``."""
    return f'pip install "hilo-protocol[{extra}]"'


def missing_modules(modules: tuple[str, ...] | list[str]) -> list[str]:
    """The modules of ``modules`` that do not import (missing or broken)."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except (ImportError, RuntimeError):  # pylsl: RuntimeError when liblsl is missing
            missing.append(_PACKAGES.get(name, name))
    return missing


def require_extra(extra: str, what: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise :class:`MissingExtra` unless the modules of ``extra`` import.

    ``what`` names the command or setting that needs them (``hilo-analyse``,
    ``optimizer=tpe``); ``modules`` narrows the check to some of the extra's modules.
    """
    missing = missing_modules(modules if modules is not None else EXTRAS[extra])
    if missing:
        raise MissingExtra(f"{what} needs the '{extra}' extra (missing: {', '.join(missing)}); "
                           f"install it with: {install_hint(extra)}")

"""Names a package exports, imported from their submodule on first use (PEP 562).

A package whose ``__init__`` imports every submodule makes each of its users pay for
all of them: ``hilo_protocol.recording`` would load the MCAP reader into every session
that only writes, ``hilo_protocol.console`` rich into every ``console=plain`` run. Such
a package's ``__init__`` instead names where each export lives::

    __getattr__ = lazy_exports(__name__, {"Recorder": "writer", "Recording": "reader"})

and imports the same names under ``if TYPE_CHECKING:`` for type checkers.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, where: dict[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``package``: ``name`` from ``package.where[name]``,
    imported on first access and then kept in the package's namespace."""

    def getattr_(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        setattr(importlib.import_module(package), name, value)
        return value

    return getattr_

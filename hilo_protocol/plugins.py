"""Entry points of installed packages that add an optimiser or a driver, read once.

``importlib.metadata`` reads every installed distribution's metadata for each lookup
(≈ 20 ms on a lab's environment); the optimisers and drivers installed cannot change
while a process runs, so each group is read once per process.
"""

from __future__ import annotations

import functools
from importlib.metadata import entry_points


@functools.cache
def plugin_entry_points(group: str) -> tuple[tuple[str, str], ...]:
    """``(name, "module:attribute")`` of every entry point of ``group``, in the order
    ``importlib.metadata`` gives them (read once per process)."""
    return tuple((ep.name, ep.value) for ep in entry_points(group=group))

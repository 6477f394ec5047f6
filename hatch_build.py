"""Hatch build hook: the simulator's closed loop compiled ahead of time, into the wheel.

``pip install .`` builds the wheel on the machine it installs on; this hook runs
``python -m hilo_protocol.sim.kernel_build`` (numba's ahead-of-time compiler, for this
machine's CPU) and puts the extension module and its manifest in
``hilo_protocol/sim/``. A process then runs the kernel without importing numba (about a
second of CPU less per simulated day; ``hilo_protocol/sim/kernel_aot.py``).

If the compilation fails (no C compiler, say), the build says so and goes on: the wheel
is then pure Python and the simulator compiles the kernel just in time, as it always
could. An editable install (``pip install -e .``) builds the module into the source
folder instead. ``HILO_NO_AOT=1`` skips the compilation.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


class KernelBuildHook(BuildHookInterface):  # type: ignore[type-arg]
    """Compiles ``hilo_protocol.sim.loop.advance_legs_python`` into the wheel."""

    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict[str, Any]) -> None:
        """Build the module; on success, ship it and mark the wheel platform-specific."""
        if self.target_name != "wheel":
            return
        if os.environ.get("HILO_NO_AOT", "").strip() not in ("", "0"):
            self.app.display_info("hilo-protocol: HILO_NO_AOT is set; the simulator's "
                                  "kernel will be compiled just in time")
            return
        editable = version == "editable"
        root = Path(self.root)
        out = root / "hilo_protocol" / "sim" if editable else Path(
            tempfile.mkdtemp(prefix="hilo-kernel-"))
        env = {**os.environ,
               "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "hilo_protocol.sim.kernel_build", str(out)],
                cwd=root, env=env, capture_output=True, text=True, timeout=900, check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            self._fallback(str(exc))
            return
        if proc.returncode != 0:
            lines = (proc.stderr or proc.stdout).strip().splitlines()
            self._fallback(lines[-1] if lines else f"exit {proc.returncode}")
            return
        if editable:
            return
        for line in proc.stdout.splitlines():
            path = Path(line.strip())
            if path.is_file():
                build_data["force_include"][str(path)] = f"hilo_protocol/sim/{path.name}"
        build_data["pure_python"] = False
        build_data["infer_tag"] = True

    def _fallback(self, reason: str) -> None:
        self.app.display_warning(
            "hilo-protocol: could not compile the simulator's kernel ahead of time "
            f"({reason}); it will be compiled just in time on first use")

"""The compiled closed loop against its pure-Python reference: the same samples, bit for bit.

:func:`hilo_protocol.sim.loop.advance_legs_python` is the kernel's source; numba compiles
that same function (:func:`~hilo_protocol.sim.loop.compiled_kernel`). Without
``fastmath`` both perform the same IEEE-754 operations in the same order, so every sample
and the state after the trial must be identical.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from hilo_protocol.controller import ControllerSettings
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.sim import SimState, draw_participant, loop
from hilo_protocol.sim.path_search import PathTables
from hilo_protocol.sim.trial import TrialSimulation
from hilo_protocol.sim.truth import adapted_state, practised_state

TABLES = PathTables.cached(path_from_fourier(NORMATIVE_FOURIER, 1000))
CONTROLLER = ControllerSettings(dead_band_rad=float(np.radians(1.0)), critical_damping=10.0,
                                torque_limit=40.0)
FIELDS = ("time_s", "angle", "reference", "tracking_error", "torque", "phase")


def simulate(seed: int, stiffness: tuple[float, float], *, jit: bool, assisted: bool = True,
             torque_limit: float = 40.0, trained: int = 1, duration_s: float = 20.0,
             state: SimState | None = None, block: int = 100, trial_seed: int = 11,
             resolution: tuple[float, float] = (0.0, 0.0)) -> tuple[SampleBlock, dict]:
    """One trial in blocks of ``block`` samples; its samples and the state after it."""
    k = np.full((2, 2), 50.0)
    k[trained] = stiffness
    sim = TrialSimulation(draw_participant(seed), TABLES, CONTROLLER, torque_limit, 100.0,
                          trained, k, assisted, duration_s, trial_seed, state or SimState(),
                          angle_resolution=resolution[0], torque_resolution=resolution[1],
                          jit=jit)
    blocks = []
    while sim.done < sim.n:
        blocks.append(sim.advance(block))
    assert sim.final_state is not None
    return SampleBlock.concatenate(blocks), sim.final_state.to_dict()


def differences(a: tuple[SampleBlock, dict], b: tuple[SampleBlock, dict]) -> list[str]:
    """What differs between two simulated trials (empty: bit-identical)."""
    out = [name for name in FIELDS
           if not np.array_equal(getattr(a[0], name), getattr(b[0], name))]
    if a[1] != b[1]:
        out.append("final state")
    return out


CASES = {
    "assisted": {"seed": 1, "stiffness": (200.0, 300.0)},
    "unassisted": {"seed": 2, "stiffness": (200.0, 300.0), "assisted": False},
    "saturating torque limit": {"seed": 3, "stiffness": (400.0, 400.0), "torque_limit": 4.0},
    "other participant, left leg, practised": {
        "seed": 5, "stiffness": (120.0, 260.0), "trained": 0, "state": practised_state(12)},
    "adapted to a stiff device, uneven blocks": {
        "seed": 4, "stiffness": (350.0, 150.0), "block": 37, "trial_seed": 3,
        "state": adapted_state(draw_participant(4), np.full((2, 2), 300.0), SimState())},
    "a bus's resolution, at 400 (half-to-even rounding in both)": {
        "seed": 1, "stiffness": (400.0, 400.0), "resolution": (1e-4, 0.01)},
    "a coarse resolution": {"seed": 6, "stiffness": (250.0, 100.0), "resolution": (0.01, 0.5)},
}


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_kernel_equals_the_pure_python_one(case: str) -> None:
    kwargs = CASES[case]
    compiled = simulate(**kwargs, jit=True)
    reference = simulate(**kwargs, jit=False)
    assert differences(compiled, reference) == []
    torque = np.abs(compiled[0].torque)
    if kwargs.get("assisted", True):
        assert torque.max() > 0.0
    else:
        assert torque.max() == 0.0
    if "torque_limit" in kwargs:  # the saturation branches of the loop ran
        assert np.mean(torque >= kwargs["torque_limit"]) > 0.05
        assert torque.max() == kwargs["torque_limit"]


def test_the_compiled_kernel_is_really_compiled() -> None:
    simulate(1, (200.0, 300.0), jit=True, duration_s=1.0)
    kernel = loop.compiled_kernel()
    assert kernel is not None and kernel is not loop.advance_legs_python
    assert loop.compile_seconds is not None
    if loop.kernel_kind == "aot":  # the install's prebuilt module (kernel_build)
        assert loop.aot_unavailable == ""
        assert type(kernel).__name__ == "builtin_function_or_method"
    else:
        assert loop.kernel_kind == "jit"
        assert kernel.py_func is loop.advance_legs_python  # type: ignore[attr-defined]
        assert kernel.signatures  # type: ignore[attr-defined]


_PREBUILT_SCRIPT = """
import json, sys
import numpy as np
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.sim import SimState, draw_participant, loop
from hilo_protocol.sim.path_search import PathTables
from hilo_protocol.sim.trial import TrialSimulation
tables = PathTables(path_from_fourier(NORMATIVE_FOURIER, 1000))
controller = ControllerSettings(dead_band_rad=0.02, critical_damping=10.0, torque_limit=40.0)
same = []
for seed, k, limit, resolution in [(1, (200.0, 300.0), 40.0, (0.0, 0.0)),
                                   (3, (400.0, 400.0), 4.0, (1e-4, 0.01))]:
    out = []
    for jit in (True, False):
        sim = TrialSimulation(draw_participant(seed), tables, controller, limit, 100.0, 1,
                              np.array([[50.0, 50.0], list(k)]), True, 5.0, 7, SimState(),
                              angle_resolution=resolution[0], torque_resolution=resolution[1],
                              jit=jit)
        block = sim.run()
        out.append((block, sim.final_state.to_dict()))
    (a, sa), (b, sb) = out
    same.append(sa == sb and all(np.array_equal(getattr(a, f), getattr(b, f))
                                 for f in ("angle", "reference", "tracking_error", "torque")))
print(json.dumps({"kind": loop.kernel_kind, "why": loop.aot_unavailable,
                  "numba": "numba" in sys.modules, "same": same,
                  "file": __import__("hilo_protocol").__file__}))
"""


def test_the_installed_prebuilt_kernel_is_the_pure_python_one_bit_for_bit(
        tmp_path: Path) -> None:
    """The installed package's kernel (the wheel's prebuilt module, hatch_build.py) gives
    the pure-Python samples and state, without importing numba. Under ``CI=true`` the
    install must have built it; elsewhere a checkout without it skips."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("HILO_", "PYTHONPATH"))}
    proc = subprocess.run([sys.executable, "-c", _PREBUILT_SCRIPT], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    import json

    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    if seen["kind"] != "aot":
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"the installed package ({seen['file']}) has no usable prebuilt "
                        f"kernel: {seen['why']}")
        pytest.skip(f"no prebuilt kernel in {seen['file']}: {seen['why']} "
                    "(python -m hilo_protocol.sim.kernel_build)")
    assert seen["same"] == [True, True]
    assert not seen["numba"]


def test_the_comparison_sees_a_difference_of_one_ulp() -> None:
    a = simulate(1, (200.0, 300.0), jit=True, duration_s=5.0)
    b = simulate(1, (200.0, float(np.nextafter(300.0, 400.0))), jit=False, duration_s=5.0)
    assert "torque" in differences(a, b)


def test_hilo_no_jit_selects_the_pure_python_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    def trial() -> TrialSimulation:
        return TrialSimulation(draw_participant(1), TABLES, CONTROLLER, 40.0, 100.0, 1,
                               np.full((2, 2), 100.0), True, 1.0, 1, SimState())

    monkeypatch.setenv(loop.NO_JIT_ENV, "1")
    assert not trial().jit
    monkeypatch.setenv(loop.NO_JIT_ENV, "0")
    assert trial().jit


_READ_ONLY_SCRIPT = """
import warnings
warnings.simplefilter("error")
import numpy as np
import hilo_protocol
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.sim import SimState, draw_participant, loop
from hilo_protocol.sim.path_search import PathTables
from hilo_protocol.sim.trial import TrialSimulation
assert hilo_protocol.__file__.startswith({root!r}), hilo_protocol.__file__
tables = PathTables(path_from_fourier(NORMATIVE_FOURIER, 1000))
controller = ControllerSettings(dead_band_rad=0.02, critical_damping=10.0, torque_limit=40.0)
sim = TrialSimulation(draw_participant(1), tables, controller, 40.0, 100.0, 1,
                      np.full((2, 2), 100.0), True, 2.0, 7, SimState())
assert sim.jit
sim.run()
print("cache:", loop.compiled_kernel().stats.cache_path)
"""


@pytest.mark.slow
def test_a_read_only_package_still_compiles_without_warnings() -> None:
    """Package folder and user cache read-only: numba compiles in memory, warns nothing."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        pkg, cache = root / "pkg", root / "cache"
        cache.mkdir()
        shutil.copytree(Path(loop.__file__).parents[1], pkg / "hilo_protocol",
                        ignore=shutil.ignore_patterns("__pycache__"))
        script = _READ_ONLY_SCRIPT.format(root=str(pkg))
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("HILO_", "NUMBA_", "PYTHON"))}
        env.update(PYTHONPATH=str(pkg), XDG_CACHE_HOME=str(cache), HOME=str(cache),
                   PYTHONDONTWRITEBYTECODE="1", HILO_NO_AOT="1")  # numba's JIT, its cache
        python = [sys.executable, "-W", "error", "-c", script]
        if os.geteuid() == 0:  # root ignores permission bits: a read-only bind mount
            if shutil.which("unshare") is None:
                pytest.skip("needs unshare(1) to make a read-only folder as root")
            mount = " && ".join(f"mount --bind {d} {d} && mount -o remount,ro,bind {d} {d}"
                                for d in (pkg, cache))
            command = ["unshare", "-m", "sh", "-c", f'{mount} && exec "$@"', "sh", *python]
        else:
            for path in (pkg, cache):
                for d in [path, *(p for p in path.rglob("*") if p.is_dir())]:
                    d.chmod(0o555)
            command = python
        proc = subprocess.run(command, env=env, cwd=tmp, capture_output=True, text=True,
                              timeout=300, check=False)
        if os.geteuid() == 0 and "mount" in proc.stderr and proc.returncode != 0:
            pytest.skip(f"cannot bind-mount here: {proc.stderr.strip()[:200]}")
        for path in (pkg, cache):  # let the temporary folder be removed
            for d in [path, *(p for p in path.rglob("*") if p.is_dir())]:
                if os.geteuid() != 0:
                    d.chmod(0o755)
        assert proc.returncode == 0, proc.stderr
        assert proc.stderr == ""
        assert "cache: None" in proc.stdout  # nowhere writable: compiled in memory

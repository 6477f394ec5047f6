"""The core types: one definition, shared by every layer, importing only numpy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

import hilo_protocol.core_types as core
import hilo_protocol.device_context as device_context
import hilo_protocol.drivers.base as base


def test_the_driver_seam_re_exports_the_same_objects() -> None:
    """A driver written against ``drivers.base`` gets the very classes the engine uses."""
    for name in ("LEGS", "JOINTS", "SampleBlock", "TrialCommand", "TrialResult",
                 "BlockCallback"):
        assert getattr(base, name) is getattr(core, name), name
    for name in ("DeviceContext", "DeviceLimits"):
        assert getattr(base, name) is getattr(device_context, name), name
    assert set(base.__all__) >= {"DeviceDriver", "SampleBlock", "TrialCommand", "TrialResult"}


def test_importing_the_core_types_loads_only_numpy_and_the_standard_library() -> None:
    """In a fresh interpreter: of our package only itself, of the rest only numpy (and
    what numpy needs) and the standard library."""
    code = ("import sys, json, hilo_protocol.core_types; "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    top = set(json.loads(out))
    ours = subprocess.run([sys.executable, "-c", code.replace("hilo_protocol.core_types",
                                                              "numpy")],
                          capture_output=True, text=True, check=True).stdout
    beside_numpy = top - set(json.loads(ours)) - set(sys.stdlib_module_names)
    assert beside_numpy == {"hilo_protocol"}, beside_numpy
    code = ("import sys, json, hilo_protocol.core_types; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('hilo_protocol'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert json.loads(out) == ["hilo_protocol", "hilo_protocol.core_types"]


def _block(n: int, start: float) -> core.SampleBlock:
    t = start + np.arange(n) / 100.0
    grid = np.arange(n * 4, dtype=float).reshape(n, 2, 2) + start
    return core.SampleBlock(time_s=t, angle=grid, reference=grid + 1, tracking_error=grid - 1,
                            torque=2 * grid, phase=(t % 1.0))


@given(st.lists(st.integers(min_value=0, max_value=20), max_size=6))
def test_concatenating_blocks_keeps_every_sample_in_order(sizes: list[int]) -> None:
    blocks = [_block(n, float(i)) for i, n in enumerate(sizes)]
    joined = core.SampleBlock.concatenate(blocks)
    assert len(joined) == sum(sizes)
    assert joined.angle.shape == (sum(sizes), 2, 2) and joined.phase.shape == (sum(sizes),)
    offset = 0
    for b in blocks:
        for name in ("time_s", "angle", "reference", "tracking_error", "torque", "phase"):
            np.testing.assert_array_equal(getattr(joined, name)[offset:offset + len(b)],
                                          getattr(b, name))
        offset += len(b)

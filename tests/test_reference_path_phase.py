"""``ReferencePath.at_phase``: the interpolation, bit for bit, in either layout."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hilo_protocol.reference_path import NORMATIVE_FOURIER, ReferencePath, path_from_fourier
from hilo_protocol.sim.participant import draw_participant, fourier_basis


def at_phase_by_rows_of_points(path: ReferencePath, phase: np.ndarray) -> np.ndarray:
    """The interpolation as it was first written: a (hip, knee) row of points each."""
    phase = np.mod(np.asarray(phase, dtype=float), 1.0)
    pos = phase * path.size
    i0 = np.floor(pos).astype(int) % path.size
    i1 = (i0 + 1) % path.size
    frac = (pos - np.floor(pos))[..., None]
    pose: np.ndarray = path.points[i0] * (1.0 - frac) + path.points[i1] * frac
    return pose


phases = arrays(np.float64, st.integers(0, 300),
                elements=st.floats(-5.0, 5.0, allow_nan=False, allow_subnormal=True))


@settings(deadline=None, max_examples=200)
@given(phase=phases, size=st.integers(3, 400))
def test_at_phase_is_the_interpolation_bit_for_bit(phase: np.ndarray, size: int) -> None:
    points = np.random.default_rng(size).normal(0.0, 0.5, (size, 2))
    path = ReferencePath(points)
    want = at_phase_by_rows_of_points(path, phase)
    got = path.at_phase(phase)
    assert got.shape == want.shape == (len(phase), 2)
    assert got.tobytes() == np.ascontiguousarray(want).tobytes()
    assert path.at_phase_rows(phase).tobytes() == np.ascontiguousarray(want.T).tobytes()


def test_at_phase_keeps_the_shape_of_its_phases() -> None:
    path = path_from_fourier(NORMATIVE_FOURIER, 200)
    phase = np.array([[0.0, 0.25, 0.5], [0.75, 1.0 - 1e-17, -1e-20]])
    assert path.at_phase(phase).shape == (2, 3, 2)
    assert path.at_phase_rows(phase).shape == (2, 2, 3)
    assert np.array_equal(path.at_phase(phase), at_phase_by_rows_of_points(path, phase))
    assert path.at_phase(0.3).shape == (2,)


@settings(deadline=None, max_examples=50)
@given(phase=arrays(np.float64, st.integers(0, 200), elements=st.floats(0.0, 0.999999)),
       seed=st.integers(1, 2000), leg=st.integers(0, 1))
def test_the_mismatch_is_the_same_in_either_layout(phase: np.ndarray, seed: int,
                                                   leg: int) -> None:
    p = draw_participant(seed)
    rows = p.mismatch_rows(leg, phase)
    assert p.mismatch(leg, phase).tobytes() == np.ascontiguousarray(rows.T).tobytes()
    assert p.mismatch(leg, phase, fourier_basis(phase, 2)).shape == (len(phase), 2)

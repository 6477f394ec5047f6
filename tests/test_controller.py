"""The path controller's pure functions and the reference path."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hilo_protocol.controller import (
    ControllerSettings,
    ControllerState,
    assistance_torque,
    damping,
    dead_band,
    error_rate_gain,
    saturate,
)
from hilo_protocol.errors import UserError
from hilo_protocol.reference_path import (
    NORMATIVE_FOURIER,
    load_path_csv,
    path_from_fourier,
    path_from_samples,
)


def test_dead_band_by_hand() -> None:
    out = dead_band(np.array([0.5, 1.5, -2.0, 1.0, -0.2]), 1.0)
    np.testing.assert_allclose(out, [0.0, 0.5, -1.0, 0.0, 0.0])


@given(st.floats(-10, 10), st.floats(0, 5))
def test_dead_band_shrinks_towards_zero(x: float, r: float) -> None:
    y = float(dead_band(np.array([x]), r)[0])
    assert abs(y) <= abs(x)
    assert abs(y) == pytest.approx(max(abs(x) - r, 0.0), abs=1e-12)
    assert y == 0.0 or np.sign(y) == np.sign(x)


def test_damping_and_torque_by_hand() -> None:
    b = damping(np.array([100.0, 400.0]), 10.0)
    np.testing.assert_allclose(b, [100.0, 200.0])  # 10·√100, 10·√400
    u = assistance_torque(np.array([100.0, 400.0]), b, np.array([0.1, -0.05]),
                          np.array([0.2, 0.0]))
    np.testing.assert_allclose(u, [100 * 0.1 + 100 * 0.2, 400 * -0.05])
    np.testing.assert_allclose(saturate(np.array([50.0, -60.0, 3.0]), 40.0), [40, -40, 3])


def test_normative_path_matches_schwartz_table() -> None:
    path = path_from_fourier(NORMATIVE_FOURIER, 1000)
    table_hip = [35.8, 32.8, 22.5, 11.4, 1.6, -5.3, -0.9, 17.9, 32.0, 36.7]
    table_knee = [5.6, 18.6, 16.5, 10.1, 6.2, 11.6, 33.9, 58.2, 49.8, 18.7]
    pts = np.degrees(path.points[::100])
    assert np.sqrt(np.mean((pts[:, 0] - table_hip) ** 2)) < 0.5
    assert np.sqrt(np.mean((pts[:, 1] - table_knee) ** 2)) < 0.5


def test_closest_point_is_the_projection_on_the_nearest_segment() -> None:
    path = path_from_fourier(NORMATIVE_FOURIER, 500)
    rng = np.random.default_rng(0)
    poses = path.points[rng.integers(0, 500, 50)] + rng.normal(0, 0.05, (50, 2))
    closest = path.closest_point(poses)
    # brute force: the projection on every segment, the nearest one
    a = path.points
    s = np.roll(a, -1, axis=0) - a
    t = np.clip(np.einsum("nmj,mj->nm", poses[:, None, :] - a, s) / np.sum(s * s, 1), 0, 1)
    proj = a + t[..., None] * s
    dist = np.linalg.norm(poses[:, None, :] - proj, axis=-1)
    np.testing.assert_allclose(np.linalg.norm(poses - closest, axis=1), dist.min(axis=1),
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(path.closest_point(path.points[7]), path.points[7])
    # between two vertices the reference is on the segment, not on a vertex
    mid = 0.5 * (path.points[10] + path.points[11])
    np.testing.assert_allclose(path.closest_point(mid), mid, atol=1e-15)
    assert path.closest_position(mid) == pytest.approx(10.5)


def test_error_rate_gain_by_hand() -> None:
    tau = 1.0 / (2.0 * np.pi * 8.0)
    assert error_rate_gain(8.0, 100.0) == pytest.approx(0.01 / (tau + 0.01))
    assert error_rate_gain(0.0, 100.0) == 1.0  # no filter: the raw backward difference


def test_controller_state_by_hand() -> None:
    settings = ControllerSettings(dead_band_rad=0.01, critical_damping=10.0, torque_limit=40.0,
                                  error_rate_cutoff_hz=0.0)
    c = ControllerState(settings, 100.0, np.array([100.0, 400.0]))
    reference = np.zeros(2)
    # first sample: Δq = dead band(0 − q); no previous error, so no rate
    u, e = c.step(np.array([-0.03, 0.005]), reference)
    np.testing.assert_allclose(e, [0.02, 0.0])
    np.testing.assert_allclose(u, [100 * 0.02, 0.0])
    # second: the raw backward difference (no filter), B = 10·√K; the knee saturates
    u, e = c.step(np.array([-0.031, -0.2]), reference)
    np.testing.assert_allclose(e, [0.021, 0.19])
    np.testing.assert_allclose(u, [100 * 0.021 + 100 * (0.021 - 0.02) / 0.01, 40.0])
    # with the low-pass, the rate moves by α of the raw difference
    filtered = ControllerState(ControllerSettings(0.01, 10.0, 40.0, 8.0), 100.0,
                               np.array([100.0, 400.0]))
    filtered.step(np.array([-0.03, 0.0]), reference)
    filtered.step(np.array([-0.04, 0.0]), reference)
    alpha = error_rate_gain(8.0, 100.0)
    np.testing.assert_allclose(filtered.rate, [alpha * 1.0, 0.0])


def test_path_from_samples_drops_repeated_last_row() -> None:
    hip = np.array([0.0, 10.0, 20.0, 10.0, 0.0])
    path = path_from_samples(hip, hip, 4)
    np.testing.assert_allclose(np.degrees(path.points[:, 0]), [0, 10, 20, 10])


def test_csv_path_round_trip(tmp_path) -> None:
    file = tmp_path / "path.csv"
    phase = np.arange(101) / 100
    rows = ["hip,knee"] + [f"{30 * np.cos(2 * np.pi * p)},{20 + 20 * np.sin(2 * np.pi * p)}"
                           for p in phase]
    file.write_text("\n".join(rows))
    path = load_path_csv(file, 200)
    assert path.size == 200
    assert np.degrees(path.points[0, 0]) == pytest.approx(30.0)


def test_csv_with_one_column_is_a_user_error(tmp_path) -> None:
    file = tmp_path / "bad.csv"
    file.write_text("hip\n1\n2\n3\n")
    with pytest.raises(UserError, match="needs columns 'hip' and 'knee'"):
        load_path_csv(file, 100)

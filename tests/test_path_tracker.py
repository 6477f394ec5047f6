"""The one path tracker against brute force: the projection on every segment.

The chunked search prunes only chunks that cannot hold the closest point and breaks ties
towards the lowest segment index, as ``argmin`` over all segments does; so the answer —
point, segment and ``t`` — is the brute-force one bit for bit, ties included, whether
poses are searched one by one (the host loop) or vectorised (analysis, feedback page).
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hilo_protocol.path_tracker import CHUNK_SEGMENTS, FEW_POSES, PathTracker
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier

NORMATIVE = path_from_fourier(NORMATIVE_FOURIER, 1000)


def assert_brute_force(tracker: PathTracker, poses: np.ndarray) -> None:
    expected = tracker.brute_force(poses)
    many = tracker.closest(poses)  # vectorised when there are many poses
    one_by_one = [tracker.closest(q[None, :]) for q in poses]  # the host loop's way
    for got in (many, tuple(np.concatenate(parts) for parts in zip(*one_by_one,
                                                                      strict=True))):
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])
        np.testing.assert_array_equal(got[2], expected[2])


angles = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(vertices=st.integers(3, 3 * CHUNK_SEGMENTS + 5), seed=st.integers(0, 2 ** 32 - 1),
       spread=st.floats(0.0, 1.0), poses=arrays(np.float64, (FEW_POSES + 3, 2),
                                                elements=angles))
def test_random_closed_paths(vertices: int, seed: int, spread: float,
                             poses: np.ndarray) -> None:
    """Self-crossing, repeated and collinear vertices included."""
    rng = np.random.default_rng(seed)
    phase = np.arange(vertices) / vertices * 2 * np.pi
    points = np.column_stack([np.cos(phase), np.sin(2 * phase)]) * 0.5
    points += spread * rng.normal(0.0, 0.3, points.shape)
    if vertices > 4:
        points[1] = points[0]  # a zero-length segment
        points[3] = 0.5 * (points[2] + points[4])  # collinear
    tracker = PathTracker(points)
    near = points[rng.integers(0, vertices, 6)] + rng.normal(0.0, 0.01, (6, 2))
    assert_brute_force(tracker, np.concatenate([poses, near, points]))  # vertices: ties


@settings(max_examples=40, deadline=None)
@given(poses=arrays(np.float64, (20, 2), elements=st.floats(-0.5, 1.5)),
       noise=st.floats(1e-6, 0.3))
def test_the_normative_path(poses: np.ndarray, noise: float) -> None:
    rng = np.random.default_rng(0)
    near = NORMATIVE.points[rng.integers(0, 1000, 20)] + rng.normal(0.0, noise, (20, 2))
    assert_brute_force(NORMATIVE.tracker, np.concatenate([poses, near]))


def test_exact_ties_go_to_the_lowest_segment() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    tracker = PathTracker(square)
    point, segment, t = tracker.closest(np.array([[0.5, 0.5], [0.0, 0.0], [1.0, 1.0]]))
    # the centre is equally far from all four sides; a vertex ends one segment and starts
    # the next (vertex 0 starts segment 0 and ends segment 3)
    assert segment.tolist() == [0, 0, 1]
    np.testing.assert_array_equal(point, [[0.5, 0.0], [0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_array_equal(t, [0.5, 0.0, 1.0])


def test_the_reference_moves_continuously_along_a_segment() -> None:
    a, b = NORMATIVE.points[100], NORMATIVE.points[101]
    poses = a + np.linspace(0.0, 1.0, 11)[:, None] * (b - a)
    np.testing.assert_allclose(NORMATIVE.closest_point(poses), poses, atol=1e-15)
    np.testing.assert_allclose(NORMATIVE.closest_position(poses), 100 + np.linspace(0, 1, 11),
                               atol=1e-9)

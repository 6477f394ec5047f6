"""The reference gait path in (hip, knee) joint-angle space, and the closest point on it.

The path is closed (one gait cycle, 0 % = heel strike) and discretised into ``M`` points
spaced uniformly in gait phase. Angles are stored in radians; sources (Fourier
coefficients, CSV files) are in degrees, as gait labs write them.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilo_protocol.errors import UserError
from hilo_protocol.path_tracker import PathTracker

#: Five-harmonic Fourier fit (degrees) of the normative path of Schwartz et al. 2008.
NORMATIVE_FOURIER: dict[str, dict[str, object]] = {
    "hip": {
        "a0": 18.45,
        "a": [20.87, -3.14, -0.10, -0.10, -0.27],
        "b": [-3.19, -1.54, 1.62, -0.09, 0.27],
    },
    "knee": {
        "a0": 22.87,
        "a": [-1.91, -13.63, -0.70, -0.87, -0.54],
        "b": [-18.75, 7.00, 4.31, 0.63, 0.73],
    },
}


def fourier_series(phase: np.ndarray, a0: float, a: list[float], b: list[float]) -> np.ndarray:
    """Evaluate ``a0 + Σ a_k cos 2πkφ + b_k sin 2πkφ`` at gait phases ``φ`` in [0, 1)."""
    phase = np.asarray(phase, dtype=float)
    k = np.arange(1, len(a) + 1)
    angle = 2.0 * np.pi * np.multiply.outer(phase, k)
    series: np.ndarray = (a0 + np.cos(angle) @ np.asarray(a, float)
                          + np.sin(angle) @ np.asarray(b, float))
    return series


@dataclass(frozen=True)
class ReferencePath:
    """A closed path of ``M`` (hip, knee) points in radians, uniform in gait phase."""

    points: np.ndarray  # (M, 2) radians, [hip, knee]

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
            raise ValueError("a reference path needs at least 3 (hip, knee) points")
        if not np.all(np.isfinite(pts)):
            raise ValueError("a reference path must contain only finite angles")
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)
        rows = np.ascontiguousarray(pts.T)  # (2, M): hip, knee, for at_phase_rows
        rows.setflags(write=False)
        object.__setattr__(self, "_rows", rows)

    @property
    def size(self) -> int:
        """Number of discretised points ``M``."""
        return int(self.points.shape[0])

    def at_phase(self, phase: np.ndarray) -> np.ndarray:
        """Reference pose (radians) at gait phases in [0, 1), linearly interpolated:
        shape ``(*phase.shape, 2)``, the last axis (hip, knee)."""
        return np.moveaxis(self.at_phase_rows(phase), 0, -1)

    def at_phase_rows(self, phase: np.ndarray) -> np.ndarray:
        """:meth:`at_phase` with the joints first: shape ``(2, *phase.shape)``, rows hip
        and knee (numpy's loops run along a trial's samples, not along two joints)."""
        phase = np.mod(np.asarray(phase, dtype=float), 1.0)
        pos = phase * self.size
        whole = np.floor(pos)
        i0 = whole.astype(np.intp) % self.size
        i1 = (i0 + 1) % self.size
        frac = pos - whole
        rows: np.ndarray = self._rows  # type: ignore[attr-defined]  # set in __post_init__
        pose: np.ndarray = (np.take(rows, i0, axis=1) * (1.0 - frac)
                            + np.take(rows, i1, axis=1) * frac)
        return pose

    def closest_point(self, q: np.ndarray) -> np.ndarray:
        """The point of the path closest to each pose ``q`` (..., 2) [rad].

        The closest point of the closed piecewise-linear path, the one tracker of the
        tool (:mod:`hilo_protocol.path_tracker`).
        """
        return self.tracker.closest_point(q)

    def closest_position(self, q: np.ndarray) -> np.ndarray:
        """Where along the path (in vertices, ``[0, M)``) the closest point of each pose is."""
        return self.tracker.position(q)

    @property
    def tracker(self) -> PathTracker:
        """The path's closest-point search (built once per process)."""
        return PathTracker.cached(self.points)


def path_from_fourier(coefficients: dict[str, dict[str, object]], points: int) -> ReferencePath:
    """Sample a Fourier description (degrees) at ``points`` phases into a path in radians."""
    phase = np.arange(points) / points
    hip = fourier_series(phase, **coefficients["hip"])  # type: ignore[arg-type]
    knee = fourier_series(phase, **coefficients["knee"])  # type: ignore[arg-type]
    return ReferencePath(np.radians(np.column_stack([hip, knee])))


def path_from_samples(hip_deg: np.ndarray, knee_deg: np.ndarray, points: int) -> ReferencePath:
    """Resample one gait cycle of hip and knee angles (degrees) to ``points`` phases.

    The samples are taken as uniformly spaced over one cycle; a last sample that repeats
    the first (0 % and 100 %) is dropped so the closed path has no doubled point.
    """
    hip = np.asarray(hip_deg, dtype=float)
    knee = np.asarray(knee_deg, dtype=float)
    if hip.size > 2 and np.isclose(hip[0], hip[-1]) and np.isclose(knee[0], knee[-1]):
        hip, knee = hip[:-1], knee[:-1]
    n = hip.size
    src = np.arange(n + 1) / n
    dst = np.arange(points) / points
    hip_r = np.interp(dst, src, np.append(hip, hip[0]))
    knee_r = np.interp(dst, src, np.append(knee, knee[0]))
    return ReferencePath(np.radians(np.column_stack([hip_r, knee_r])))


#: The largest gap (degrees, per joint) between a CSV path's last and first row that is
#: bridged; beyond it the file is refused (``path.max_closing_gap_deg``). A recorded cycle
#: from heel strike to heel strike closes to within stride-to-stride variability (≤ 3.1°
#: in the simulated participants S1–S6), the normative path to ≈ 1° at 20 rows or more
#: (docs/config.md).
MAX_CLOSING_GAP_DEG = 10.0


def closing_gap_deg(hip_deg: np.ndarray, knee_deg: np.ndarray) -> tuple[float, float]:
    """The (hip, knee) gap in degrees between one cycle's last and first sample.

    A last sample that repeats the first (0 % and 100 %) closes the cycle: its gap is the
    one before it, as :func:`path_from_samples` drops it.
    """
    hip = np.asarray(hip_deg, dtype=float)
    knee = np.asarray(knee_deg, dtype=float)
    if hip.size > 2 and np.isclose(hip[0], hip[-1]) and np.isclose(knee[0], knee[-1]):
        hip, knee = hip[:-1], knee[:-1]
    return float(abs(hip[-1] - hip[0])), float(abs(knee[-1] - knee[0]))


#: The smallest range of motion (degrees, max − min over the cycle) a path may have on
#: each joint (``path.min_range_of_motion_deg``). A cycle in degrees spans far more: the
#: normative path 42.5° (hip) and 54.9° (knee), the strides of the simulated participants
#: S1–S6 at least 30.4° and 44.4° (1132 strides, docs/config.md); the same cycle in
#: radians spans under 1 (any physiological one under 2.6), so 5° tells them apart.
MIN_RANGE_OF_MOTION_DEG = 5.0
#: The largest angle (degrees, either sign, either joint) a path may reach
#: (``path.max_abs_angle_deg``); beyond a half turn an angle is in another unit or wrapped.
MAX_ABS_ANGLE_DEG = 180.0


def check_degrees(where: str, hip_deg: np.ndarray, knee_deg: np.ndarray,
                  min_range_of_motion_deg: tuple[float, float] = (MIN_RANGE_OF_MOTION_DEG,
                                                                  MIN_RANGE_OF_MOTION_DEG),
                  max_abs_angle_deg: float = MAX_ABS_ANGLE_DEG,
                  question: str = "is the file in radians?") -> None:
    """Refuse a cycle of angles that cannot be degrees of walking, naming ``where``.

    Each joint must span at least its ``min_range_of_motion_deg`` (hip, knee) — a path
    in radians spans less than 3 — and no angle may pass ±``max_abs_angle_deg``. The
    message on too small a range asks ``question`` and suggests the conversion.
    """
    for joint, angles, least in (("hip", hip_deg, min_range_of_motion_deg[0]),
                                 ("knee", knee_deg, min_range_of_motion_deg[1])):
        angles = np.asarray(angles, dtype=float)
        span = float(np.ptp(angles))
        if span < least:
            raise UserError(
                f"{where}: {joint} spans {span:.2g}° — {question} multiply by 180/π (a "
                "walking cycle spans tens of degrees; the least accepted is "
                f"path.min_range_of_motion_deg.{joint}={least:g}°)")
        peak = float(np.max(np.abs(angles)))
        if peak > max_abs_angle_deg:
            raise UserError(
                f"{where}: {joint} reaches {peak:.4g}°, beyond ±path.max_abs_angle_deg="
                f"{max_abs_angle_deg:g}° — give joint angles in degrees (not wrapped to "
                "0…360°, not in hundredths)")


def _first_non_finite(hip: np.ndarray, knee: np.ndarray, hip_column: str,
                      knee_column: str) -> str | None:
    for row, (h, k) in enumerate(zip(hip, knee, strict=True), start=2):  # row 1: header
        for column, value in ((hip_column, h), (knee_column, k)):
            if not np.isfinite(value):
                return f"row {row}, column {column!r} is {value}"
    return None


def load_path_csv(path: Path, points: int, hip_column: str = "hip", knee_column: str = "knee",
                  max_closing_gap_deg: float = MAX_CLOSING_GAP_DEG,
                  min_range_of_motion_deg: tuple[float, float] = (MIN_RANGE_OF_MOTION_DEG,
                                                                  MIN_RANGE_OF_MOTION_DEG),
                  max_abs_angle_deg: float = MAX_ABS_ANGLE_DEG) -> ReferencePath:
    """Load a lab's reference path: a CSV with hip and knee angle columns (degrees).

    The rows are one closed gait cycle: a gap of up to ``max_closing_gap_deg`` (either
    joint) between the last row and the first is bridged by the path's closing segment;
    a larger one is refused. Every angle must be finite and the cycle plausible in
    degrees (:func:`check_degrees`). Raises :class:`UserError` naming the file and the
    problem for anything malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"reference path file not found: {path}")
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = [c for c in (hip_column, knee_column) if c not in header]
            if missing:
                raise UserError(
                    f"reference path {path}: needs columns {hip_column!r} and {knee_column!r} "
                    f"(degrees over one gait cycle), found {header}"
                )
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise UserError(f"reference path {path}: not a readable CSV ({exc})") from None
    try:
        hip = np.array([float(r[hip_column]) for r in rows])
        knee = np.array([float(r[knee_column]) for r in rows])
    except (TypeError, ValueError) as exc:
        raise UserError(f"reference path {path}: every angle must be a number ({exc})") from None
    if hip.size < 3:
        raise UserError(f"reference path {path}: needs at least 3 rows, found {hip.size}")
    bad = _first_non_finite(hip, knee, hip_column, knee_column)
    if bad is not None:
        raise UserError(f"reference path {path}: angles must be finite numbers of degrees, "
                        f"but {bad}")
    check_degrees(f"reference path {path}", hip, knee, min_range_of_motion_deg,
                  max_abs_angle_deg)
    gap_hip, gap_knee = closing_gap_deg(hip, knee)
    if max(gap_hip, gap_knee) > max_closing_gap_deg:
        raise UserError(
            f"reference path {path}: does not close — its last row is {gap_hip:.1f}° (hip) "
            f"and {gap_knee:.1f}° (knee) from its first, more than "
            f"path.max_closing_gap_deg={max_closing_gap_deg:g}°: give one gait cycle "
            "(heel strike to heel strike), or raise path.max_closing_gap_deg")
    return path_from_samples(hip, knee, points)

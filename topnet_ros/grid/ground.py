"""Ground surface: a robust plane fit and the ground / non-ground split (paper, section 3.1).

The paper fits one plane per scan by nonlinear least squares on point-to-plane distances
with a Cauchy loss of 5 cm scale, then drops every point whose signed distance to the plane
is below 0.2 m. Here the same objective is minimised by iteratively reweighted least
squares (IRLS): with Cauchy weights ``w = 1 / (1 + (e / s)^2)`` each step is a weighted
orthogonal regression, solved exactly as the smallest eigenvector of the weighted 3 x 3
covariance. A fixed point of that iteration is a stationary point of
``sum(s^2 log(1 + e^2 / s^2))``.

The Cauchy loss is not convex, so the fit is seeded with the nominal plane
``z = -sensor_height`` (KITTI: 1.73 m) and run with a graduated scale, 1.0 m down to the
paper's 0.05 m, so that a road a few decimetres off the nominal height is still found.
Only points within ``band_m`` of the nominal plane take part (at most ``max_points`` of
them, evenly strided), which keeps the fit under a millisecond.

Fallback: with fewer than ``min_points`` candidates, a normal tilted more than
``max_tilt_deg`` from vertical, or a plane whose height under the sensor is more than
``max_offset_m`` from the nominal one, the nominal plane is used and ``GroundFit.fitted``
is False with a ``reason``: ground removal then still happens, against the nominal plane.

Planes are ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, ``(a, b, c)`` a unit normal
pointing up (c > 0), so ``a x + b y + c z + d`` is the signed height above the plane (m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

# Graduated Cauchy scales (m) and the most IRLS steps at each; the last is the paper's.
_SCALES_M = np.array([1.0, 0.5, 0.25, 0.1, 0.05])
_STEPS = np.array([3, 3, 3, 5, 30])
# IRLS stops at a scale when the plane moves less than this (normal and offset, m).
_TOLERANCE = 1e-7


@dataclass(frozen=True)
class GroundFit:
    """The ground plane of one scan.

    Attributes:
        plane: (a, b, c, d), unit normal up; signed height above it = a x + b y + c z + d (m).
        fitted: False when the nominal plane z = -sensor_height was used instead.
        reason: why the fit was not used ('' when fitted).
        candidates: points that took part in the fit.
        inliers: candidates within 3 scales (0.15 m) of the plane.
        iterations: IRLS steps taken.
    """

    plane: tuple[float, float, float, float]
    fitted: bool
    reason: str = ''
    candidates: int = 0
    inliers: int = 0
    iterations: int = 0

    @property
    def tilt_deg(self) -> float:
        """Angle between the plane normal and +z (degrees)."""
        return math.degrees(math.acos(min(1.0, abs(self.plane[2]))))

    @property
    def height_at_origin_m(self) -> float:
        """z of the plane below the sensor (x = y = 0), m."""
        return -self.plane[3] / self.plane[2]


def nominal_plane(sensor_height: float) -> tuple[float, float, float, float]:
    """The flat ground ``z = -sensor_height`` as (a, b, c, d)."""
    return (0.0, 0.0, 1.0, float(sensor_height))


def fit_ground_plane(
    xyz: np.ndarray,
    sensor_height: float = 1.73,
    *,
    scale_m: float = 0.05,
    band_m: float = 1.0,
    max_points: int = 10000,
    min_points: int = 50,
    max_tilt_deg: float = 15.0,
    max_offset_m: float = 0.75,
) -> GroundFit:
    """Robust (Cauchy, IRLS) ground plane of a scan.

    Args:
        xyz: (N, >=3) float32 or float64, x y z in the sensor frame (m).
        sensor_height: sensor height above the ground (m); seeds the fit.
        scale_m: final Cauchy scale (m); the paper's 0.05.
        band_m: only points with ``|z + sensor_height| < band_m`` take part.
        max_points: at most this many candidates (an even stride through them).
        min_points: fewer candidates than this -> nominal plane.
        max_tilt_deg: a fitted normal tilted more than this -> nominal plane.
        max_offset_m: a fitted plane this far (under the sensor) from nominal -> nominal plane.

    Returns:
        A GroundFit; ``plane`` is always usable.
    """
    nominal = nominal_plane(sensor_height)
    z = xyz[:, 2]
    index = np.flatnonzero(np.abs(z + sensor_height) < band_m)
    if index.size < min_points:
        reason = f'{index.size} points within {band_m} m of the nominal ground (< {min_points})'
        return GroundFit(nominal, False, reason, candidates=int(index.size))
    if index.size > max_points:
        stride = -(-index.size // max_points)  # ceil: at most max_points remain
        index = index[::stride]
    candidates = np.ascontiguousarray(xyz[index, :3], dtype=np.float64)
    scales = np.maximum(_SCALES_M, scale_m)
    scales[-1] = scale_m
    plane, iterations = _irls(candidates, np.array(nominal), scales)
    a, b, c, d = (float(v) for v in plane)
    inliers = int(np.count_nonzero(np.abs(candidates @ plane[:3] + d) < 3.0 * scale_m))
    fit = GroundFit((a, b, c, d), True, '', int(index.size), inliers, int(iterations))
    reason = ''
    if not all(math.isfinite(v) for v in (a, b, c, d)) or c <= 0.0:
        reason = 'the fit did not converge to a finite upward plane'
    elif fit.tilt_deg > max_tilt_deg:
        reason = f'fitted plane tilted {fit.tilt_deg:.1f} deg (> {max_tilt_deg})'
    elif abs(fit.height_at_origin_m + sensor_height) > max_offset_m:
        reason = (
            f'fitted plane {fit.height_at_origin_m:.2f} m under the sensor, nominal '
            f'{-sensor_height:.2f} m (off by > {max_offset_m} m)'
        )
    if reason:
        return GroundFit(nominal, False, reason, fit.candidates, 0, fit.iterations)
    return fit


def height_above_plane(xyz: np.ndarray, plane: tuple[float, float, float, float]) -> np.ndarray:
    """Signed height (m) of each point above ``plane``: (N, >=3) -> (N,) float64."""
    a, b, c, d = plane
    return xyz[:, 0] * a + xyz[:, 1] * b + xyz[:, 2] * c + d


def _irls(p: np.ndarray, plane: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, int]:
    """Cauchy IRLS on orthogonal distances from the seed ``plane`` (4,); (plane, steps)."""
    moments = np.empty(10)
    total = 0
    for scale, steps in zip(scales, _STEPS):
        for _ in range(int(steps)):
            _weighted_moments(p, plane, 1.0 / (scale * scale), moments)
            total += 1
            sw = moments[0]
            if not sw > 0.0:
                return plane, total
            centre = moments[1:4] / sw
            second = np.empty((3, 3))
            second[np.triu_indices(3)] = moments[4:] / sw
            second = np.triu(second) + np.triu(second, 1).T
            _, vectors = np.linalg.eigh(second - np.outer(centre, centre))
            normal = vectors[:, 0] * (1.0 if vectors[2, 0] >= 0.0 else -1.0)
            normal /= np.linalg.norm(normal)
            new = np.append(normal, -normal @ centre)
            change = float(np.abs(new - plane).sum())
            plane = new
            if change < _TOLERANCE:
                break
    return plane, total


@numba.njit(cache=True, nogil=True)
def _weighted_moments(p, plane, inv_s2, out):  # pragma: no cover
    # out = [sum w, sum w x, sum w y, sum w z, sum w xx, xy, xz, yy, yz, zz] with Cauchy
    # weights w = 1 / (1 + e^2 / s^2) of the orthogonal distances e to ``plane``.
    out[:] = 0.0
    for k in range(p.shape[0]):
        x = p[k, 0]
        y = p[k, 1]
        z = p[k, 2]
        e = plane[0] * x + plane[1] * y + plane[2] * z + plane[3]
        w = 1.0 / (1.0 + e * e * inv_s2)
        out[0] += w
        out[1] += w * x
        out[2] += w * y
        out[3] += w * z
        out[4] += w * x * x
        out[5] += w * x * y
        out[6] += w * x * z
        out[7] += w * y * y
        out[8] += w * y * z
        out[9] += w * z * z


def above_plane_mask(
    points: np.ndarray,
    plane: tuple[float, float, float, float],
    clearance_m: float,
    within: np.ndarray | None = None,
) -> np.ndarray:
    """Non-ground mask: points at least ``clearance_m`` above ``plane`` (and in ``within``).

    Args:
        points: (N, >=3) float32, sensor frame (m).
        plane: (a, b, c, d) with an upward unit normal.
        clearance_m: points whose signed height is below this are ground (paper: 0.2 m).
        within: optional (N,) bool; points outside it are False in the result.

    Returns:
        (N,) bool.
    """
    out = np.empty(points.shape[0], dtype=np.bool_)
    if within is None:
        within = np.ones(points.shape[0], dtype=np.bool_)
    _above_plane(points, within, np.asarray(plane, dtype=np.float64), float(clearance_m), out)
    return out


@numba.njit(cache=True, nogil=True)
def _above_plane(points, within, plane, clearance, out):  # pragma: no cover
    for k in range(points.shape[0]):
        h = (
            plane[0] * np.float64(points[k, 0])
            + plane[1] * np.float64(points[k, 1])
            + plane[2] * np.float64(points[k, 2])
            + plane[3]
        )
        out[k] = within[k] and h >= clearance

"""Ground surface: a robust plane fit and the ground / non-ground split (paper, section 3.1).

The paper fits one plane per scan by nonlinear least squares on point-to-plane distances
with a Cauchy loss of 5 cm scale, then drops every point whose signed distance to the plane
is below 0.2 m. Here the same objective, ``sum(s^2 log(1 + e^2 / s^2))`` over orthogonal
distances e, is minimised over the three plane parameters (tilt about two axes, offset) by
Newton steps with the loss's exact first and second derivatives and a backtracking line
search (the "equivalent" of IRLS). The Cauchy cost is not convex: where its Hessian has a
negative eigenvalue the step uses the eigenvalue's magnitude (a saddle-free Newton step),
so the fit descends through saddles instead of stalling. Plain IRLS (the Gauss-Newton step
of a robust loss) was tried first: it creeps along the coupled tilt / offset direction and
on KITTI frame 000001 stopped 0.7 degrees off in lateral tilt after 30 steps; the Newton
steps converge in 10-20. The whole fit is one numba kernel.

The fit is seeded with the nominal plane ``z = -sensor_height`` (KITTI: 1.73 m) and run
with a graduated scale, 0.5 m, 0.2 m, then the paper's 0.05 m, so that a road a few
decimetres off the nominal height is still found. Only points within ``band_m`` of the
nominal plane take part (at most ``max_points`` of them, an even stride), which keeps the
fit near a millisecond.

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

from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

# Graduated Cauchy scales (m) and the most Newton steps at each; the last is the paper's.
_SCALES_M = np.array([0.5, 0.2, 0.05])
_STEPS = np.array([3, 3, 30])
# A scale's steps stop when the plane moves less than this (normal and offset, m).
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
        iterations: Newton steps taken.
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
    sensor_height: float = KITTI_SENSOR_HEIGHT_M,
    *,
    scale_m: float = 0.05,
    band_m: float = 1.0,
    max_points: int = 3000,
    min_points: int = 50,
    max_tilt_deg: float = 15.0,
    max_offset_m: float = 0.75,
) -> GroundFit:
    """Robust (Cauchy loss) ground plane of a scan.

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
    plane, iterations = _fit_plane(candidates, np.array(nominal), scales, _STEPS, _TOLERANCE)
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


@numba.njit(cache=True, nogil=True, inline='always')
def _dot3(a, b):  # pragma: no cover
    # numba's ``@`` needs SciPy's BLAS; three products need none.
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True, nogil=True)
def _cauchy_pass(p, c, n, u, v, h, s, out):  # pragma: no cover
    # Cost, gradient and Hessian of sum rho(e^2), rho(r) = s^2 log(1 + r / s^2), for the
    # plane n . (x - c) + h = 0 in the parameters (alpha, beta, h), where the normal tilts
    # as n + alpha u + beta v (renormalised). out = [cost, g (3), H00 H01 H02 H11 H12 H22].
    inv_s2 = 1.0 / (s * s)
    cost = g0 = g1 = g2 = h00 = h01 = h02 = h11 = h12 = h22 = 0.0
    for k in range(p.shape[0]):
        qx = p[k, 0] - c[0]
        qy = p[k, 1] - c[1]
        qz = p[k, 2] - c[2]
        nq = n[0] * qx + n[1] * qy + n[2] * qz
        e = nq + h
        r = e * e * inv_s2
        w = 1.0 / (1.0 + r)  # rho'(e^2)
        a = u[0] * qx + u[1] * qy + u[2] * qz  # d e / d alpha
        b = v[0] * qx + v[1] * qy + v[2] * qz  # d e / d beta
        cost += math.log1p(r)
        ge = 2.0 * w * e
        g0 += ge * a
        g1 += ge * b
        g2 += ge
        # 2 rho' + 4 rho'' e^2 with rho'' = -w^2 / s^2; the normal's own curvature about c
        # adds -ge * nq on the two tilt diagonals.
        full = 2.0 * w - 4.0 * w * w * r
        curv = ge * nq
        h00 += full * a * a - curv
        h01 += full * a * b
        h02 += full * a
        h11 += full * b * b - curv
        h12 += full * b
        h22 += full
    out[0] = cost * s * s
    out[1] = g0
    out[2] = g1
    out[3] = g2
    out[4] = h00
    out[5] = h01
    out[6] = h02
    out[7] = h11
    out[8] = h12
    out[9] = h22


@numba.njit(cache=True, nogil=True)
def _cauchy_cost(p, c, n, h, s):  # pragma: no cover
    inv_s2 = 1.0 / (s * s)
    cost = 0.0
    for k in range(p.shape[0]):
        e = n[0] * (p[k, 0] - c[0]) + n[1] * (p[k, 1] - c[1]) + n[2] * (p[k, 2] - c[2]) + h
        cost += math.log1p(e * e * inv_s2)
    return cost * s * s


@numba.njit(cache=True, nogil=True)
def _saddle_free_step(hess, grad):  # pragma: no cover
    # Newton step with the Hessian's eigenvalues replaced by their absolute values (floored),
    # so that the step descends also where the non-convex Cauchy cost curves downwards.
    # Cyclic Jacobi rotations diagonalise the symmetric 3 x 3 Hessian.
    a = hess.copy()
    vec = np.eye(3)
    for _ in range(12):
        off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
        if off <= 1e-30 * (a[0, 0] ** 2 + a[1, 1] ** 2 + a[2, 2] ** 2):
            break
        for pi, qi in ((0, 1), (0, 2), (1, 2)):
            if a[pi, qi] == 0.0:
                continue
            theta = 0.5 * (a[qi, qi] - a[pi, pi]) / a[pi, qi]
            t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
            cs = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * cs
            for k in range(3):  # columns
                akp = a[k, pi]
                akq = a[k, qi]
                a[k, pi] = cs * akp - sn * akq
                a[k, qi] = sn * akp + cs * akq
            for k in range(3):  # rows
                apk = a[pi, k]
                aqk = a[qi, k]
                a[pi, k] = cs * apk - sn * aqk
                a[qi, k] = sn * apk + cs * aqk
            for k in range(3):
                vkp = vec[k, pi]
                vkq = vec[k, qi]
                vec[k, pi] = cs * vkp - sn * vkq
                vec[k, qi] = sn * vkp + cs * vkq
    top = max(abs(a[0, 0]), abs(a[1, 1]), abs(a[2, 2]))
    step = np.zeros(3)
    for k in range(3):
        lam = max(abs(a[k, k]), 1e-9 * top, 1e-300)
        proj = vec[0, k] * grad[0] + vec[1, k] * grad[1] + vec[2, k] * grad[2]
        for r in range(3):
            step[r] -= vec[r, k] * proj / lam
    return step


@numba.njit(cache=True, nogil=True)
def _tangents(n):  # pragma: no cover
    # Two unit vectors orthogonal to n and to each other (n is near +z for a ground plane).
    ax = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ax - _dot3(ax, n) * n
    u /= math.sqrt(_dot3(u, u))
    v = np.array([n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]])
    return u, v


@numba.njit(cache=True, nogil=True)
def _fit_plane(p, seed, scales, steps, tolerance):  # pragma: no cover
    """Minimise the Cauchy cost from ``seed`` (4,) at each scale in turn.

    Returns (plane (4,), iterations). Steps are saddle-free Newton steps with a backtracking
    line search (the cost must not rise).
    """
    c = np.zeros(3)
    for k in range(p.shape[0]):
        c += p[k]
    c /= max(p.shape[0], 1)
    n = seed[:3] / math.sqrt(_dot3(seed[:3], seed[:3]))
    h = _dot3(n, c) + seed[3]
    out = np.empty(10)
    hess = np.empty((3, 3))
    total = 0
    for level in range(scales.shape[0]):
        s = scales[level]
        for _ in range(steps[level]):
            total += 1
            u, v = _tangents(n)
            _cauchy_pass(p, c, n, u, v, h, s, out)
            hess[0, 0] = out[4]
            hess[0, 1] = hess[1, 0] = out[5]
            hess[0, 2] = hess[2, 0] = out[6]
            hess[1, 1] = out[7]
            hess[1, 2] = hess[2, 1] = out[8]
            hess[2, 2] = out[9]
            step = _saddle_free_step(hess, out[1:4])
            scale = 1.0
            moved = False
            for _ in range(20):
                n_new = n + scale * (step[0] * u + step[1] * v)
                n_new /= math.sqrt(_dot3(n_new, n_new))
                h_new = h + scale * step[2]
                if _cauchy_cost(p, c, n_new, h_new, s) <= out[0]:
                    moved = True
                    break
                scale *= 0.5
            if not moved:
                break
            change = abs(h_new - h) + math.sqrt(_dot3(n_new - n, n_new - n))
            n = n_new
            h = h_new
            if change < tolerance:
                break
    plane = np.empty(4)
    plane[:3] = n
    plane[3] = h - _dot3(n, c)
    return plane, total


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

"""The simulator's ray-casting kernels against plain references (march and bisect)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topnet_ros.data.sim import raycast as rc
from topnet_ros.data.sim.primitives import Placement, PrimitiveBuffer, box_planes, prism_planes


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    """The three components of a point or direction, as the kernels take them (mypy cannot
    count the parameters a star-unpacked array fills)."""
    return v[0], v[1], v[2]


def _inside(arr, k: int, p: np.ndarray) -> np.ndarray:
    """Plain point-in-primitive test from the definitions in raycast.py; p (M, 3) -> (M,)."""
    par = arr.prim_par[k]
    c, s = par[rc.P_COS], par[rc.P_SIN]
    d = np.atleast_2d(p) - par[[rc.P_CX, rc.P_CY, rc.P_CZ]]
    x, y, z = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]
    typ = arr.prim_type[k]
    a, b, cc = par[rc.P_A], par[rc.P_B], par[rc.P_C]
    if typ == rc.PRIM_CONVEX:
        first, n = arr.plane_start[k], arr.plane_count[k]
        planes = arr.planes[first : first + n]
        return np.all(np.column_stack([x, y, z]) @ planes[:, :3].T <= planes[:, 3], axis=1)
    if typ == rc.PRIM_ELLIPSOID:
        return (x / a) ** 2 + (y / b) ** 2 + (z / cc) ** 2 <= 1.0
    if typ == rc.PRIM_VCYL:
        return ((x / a) ** 2 + (y / b) ** 2 <= 1.0) & (np.abs(z) <= cc)
    return (x * x + z * z <= a * a) & (np.abs(y) <= b)


def _reference_entry(
    inside, o: np.ndarray, d: np.ndarray, t_max: float, step: float = 2e-3
) -> float:
    """First t where inside(o + t d) holds: sample in small steps, then bisect."""
    ts = np.arange(step, t_max, step)
    hits = np.flatnonzero(inside(o + ts[:, None] * d))
    if len(hits) == 0:
        return math.inf
    hi = ts[hits[0]]
    lo = hi - step
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if inside((o + mid * d)[None])[0]:
            hi = mid
        else:
            lo = mid
    return hi


def _random_primitives(rng: np.random.Generator) -> PrimitiveBuffer:
    buf = PrimitiveBuffer()
    for k in range(4):
        centre = np.array([rng.uniform(3, 6), rng.uniform(-2, 2), rng.uniform(-1, 1)])
        yaw = rng.uniform(-math.pi, math.pi)
        if k == 0:
            rot = Placement(buf, 0, 0, 0, 0, 0)
            del rot
            pitch = rng.uniform(-0.5, 0.5)
            rmat = np.array(
                [
                    [math.cos(pitch), 0, math.sin(pitch)],
                    [0, 1, 0],
                    [-math.sin(pitch), 0, math.cos(pitch)],
                ]
            )
            buf.add_convex(centre, yaw, box_planes((0.6, 0.3, 0.4), rmat), 1.0, k, 0, 0.5)
        elif k == 1:
            profile = np.array([[-1.0, 0.0], [1.0, 0.0], [1.1, 0.4], [0.2, 0.9], [-0.9, 0.7]])
            planes, _ = prism_planes(profile - [0.0, 0.45], 0.5, math.radians(10), -0.45)
            buf.add_convex(centre, yaw, planes, 1.6, k, 0, 0.5)
        elif k == 2:
            buf.add_ellipsoid(centre, yaw, (0.7, 0.4, 0.5), k, 0, 0.5)
        else:
            if rng.random() < 0.5:
                buf.add_vcyl(centre, yaw, (0.5, 0.3), 0.6, k, 0, 0.5)
            else:
                buf.add_hcyl(centre, yaw, 0.45, 0.3, k, 0, 0.5)
    return buf


@pytest.mark.parametrize('seed', range(6))
def test_primitive_entry_matches_marching_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    arr = _random_primitives(rng).arrays()
    for k in range(len(arr.prim_type)):
        centre = arr.prim_par[k, [rc.P_CX, rc.P_CY, rc.P_CZ]]
        for _ in range(12):
            o = np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)])
            target = centre + rng.uniform(-0.8, 0.8, 3)
            d = (target - o) / np.linalg.norm(target - o)
            t_in, t_out, nx, ny, nz = rc._intersect(
                k,
                *_xyz(o),
                *_xyz(d),
                arr.prim_type,
                arr.prim_par,
                arr.plane_start,
                arr.plane_count,
                arr.planes,
            )
            ref = _reference_entry(lambda p, k=k: _inside(arr, k, p), o, d, 12.0)
            hit = t_in <= t_out and t_in > 0
            if math.isinf(ref):
                assert not hit
                continue
            assert hit
            assert t_in == pytest.approx(ref, abs=1e-5)
            # The normal points against the ray and is a unit vector.
            assert np.hypot(np.hypot(nx, ny), nz) == pytest.approx(1.0)
            assert nx * d[0] + ny * d[1] + nz * d[2] < 1e-9


def _scene_ground(psi: float = 0.1, curv: float = 1 / 800.0, bumps: bool = True):
    g = np.zeros(rc.N_GROUND)
    g[rc.G_Z0] = -1.73
    g[rc.G_GX], g[rc.G_GY] = 0.01, -0.005
    g[rc.G_CURV] = curv
    g[rc.G_OX], g[rc.G_OY] = 0.5, -2.0
    g[rc.G_CPSI], g[rc.G_SPSI] = math.cos(psi), math.sin(psi)
    if bumps:
        g[rc.G_BUMP : rc.G_BUMP + 8] = [0.015, 0.5, 0.2, 0.3, 0.01, -0.1, 0.6, 1.0]
    edges = np.array([-9.0, -6.0, -1.0, 4.0, 7.0])
    # A crowned road between the kerbs (bands 2 and 3), flat sidewalks and verges.
    slopes = np.array([0.0, 0.0, 0.02, -0.02, 0.0, 0.0])
    offsets = np.array([0.2, 0.14, 0.02, -0.02, 0.1, 0.3])
    return g, edges, offsets, slopes


def _ground_ref(g, edges, offsets, slopes, p: np.ndarray) -> np.ndarray:
    """Ground height at points p (M, 3) (base + band offset), written from the definition."""
    x, y = p[:, 0], p[:, 1]
    u = g[rc.G_CPSI] * (x - g[rc.G_OX]) + g[rc.G_SPSI] * (y - g[rc.G_OY])
    lat = -g[rc.G_SPSI] * (x - g[rc.G_OX]) + g[rc.G_CPSI] * (y - g[rc.G_OY])
    z = g[rc.G_Z0] + g[rc.G_GX] * x + g[rc.G_GY] * y + 0.5 * g[rc.G_CURV] * u * u
    z = z + g[8] * np.sin(g[9] * x + g[10] * y + g[11])
    z = z + g[12] * np.sin(g[13] * x + g[14] * y + g[15])
    band = np.searchsorted(edges, lat, side='right')
    return z + offsets[band] + slopes[band] * lat


@pytest.mark.parametrize('bumps', [False, True])
def test_ground_hit_matches_marching_reference(bumps: bool) -> None:
    g, edges, offsets, slopes = _scene_ground(bumps=bumps)
    rng = np.random.default_rng(4)
    n_kerb = 0
    for _ in range(300):
        el = math.radians(rng.uniform(-25.0, -2.0))
        az = rng.uniform(-math.pi, math.pi)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        o = np.array([0.0, 0.0, 0.2])
        t, code, nx, ny, nz = rc._ground_hit(*_xyz(o), *_xyz(d), 100.0, g, edges, offsets, slopes)
        ref = _reference_entry(
            lambda p: p[:, 2] < _ground_ref(g, edges, offsets, slopes, p), o, d, 100.0, step=0.002
        )
        if math.isinf(ref):
            assert t < 0
            continue
        assert t == pytest.approx(ref, abs=2e-5)
        p = o + t * d
        lat = -g[rc.G_SPSI] * (p[0] - g[rc.G_OX]) + g[rc.G_CPSI] * (p[1] - g[rc.G_OY])
        if code <= rc.HIT_KERB_BASE:
            n_kerb += 1
            edge = rc.HIT_KERB_BASE - code
            assert lat == pytest.approx(edges[edge], abs=1e-6)
            assert nz == 0.0 and nx * d[0] + ny * d[1] < 0
        else:
            band = rc.HIT_GROUND_BASE - code
            assert band == np.searchsorted(edges, lat, side='right')
            assert nz > 0.99
            # The normal is the gradient of the height (camber included), checked numerically.
            eps = 1e-4
            zx = (
                _ground_ref(g, edges, offsets, slopes, (p + [eps, 0, 0])[None])
                - _ground_ref(g, edges, offsets, slopes, (p - [eps, 0, 0])[None])
            )[0] / (2 * eps)
            if not bumps:
                assert -nx / nz == pytest.approx(zx, abs=1e-6)
    assert n_kerb > 0  # the rays do meet kerb faces


def _cast(arr, origins, dirs, bins, ground, edges, offsets, slopes, seed=1):
    return rc.cast_rays(
        origins,
        dirs,
        100.0,
        np.arange(len(dirs), dtype=np.int64),
        arr.prim_type,
        arr.prim_par,
        arr.prim_obj,
        arr.plane_start,
        arr.plane_count,
        arr.planes,
        bins[0],
        bins[1],
        ground,
        edges,
        offsets,
        slopes,
        seed,
    )


def _fan(n: int, rng: np.random.Generator, origin_jitter: float = 0.0):
    el = np.radians(rng.uniform(-25.0, 3.0, n))
    az = rng.uniform(-math.pi, math.pi, n)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    origins = np.zeros((n, 3))
    origins[:, :2] = rng.uniform(-origin_jitter, origin_jitter, (n, 2))
    origins[:, 2] = 0.15
    return origins, dirs


def test_cast_rays_is_the_nearest_of_all_primitives_and_ground() -> None:
    rng = np.random.default_rng(7)
    buf = PrimitiveBuffer()
    for k in range(30):
        az = rng.uniform(-math.pi, math.pi)
        r = rng.uniform(2.0, 30.0)
        centre = np.array([r * math.cos(az), r * math.sin(az), rng.uniform(-1.5, 0.5)])
        buf.add_convex(centre, rng.uniform(-3, 3), box_planes((1.0, 0.5, 0.7)), 1.2, k, 0, 0.4)
    arr = buf.arrays()
    g, edges, offsets, slopes = _scene_ground()
    origins, dirs = _fan(3000, rng, origin_jitter=0.3)
    bins = rc.build_azimuth_bins(arr.prim_par, 0.45, rc.N_AZIMUTH_BINS)
    t, code, _ = _cast(arr, origins, dirs, bins, g, edges, offsets, slopes)
    # Reference: every primitive for every ray, and the ground alone.
    for i in range(0, len(dirs), 7):
        best, best_code = math.inf, rc.HIT_NONE
        for k in range(len(arr.prim_type)):
            t_in, t_out, *_ = rc._intersect(
                k,
                *_xyz(origins[i]),
                *_xyz(dirs[i]),
                arr.prim_type,
                arr.prim_par,
                arr.plane_start,
                arr.plane_count,
                arr.planes,
            )
            if t_in <= t_out and t_in > 0 and t_in < best:
                best, best_code = t_in, k
        tg, gcode, *_ = rc._ground_hit(
            *_xyz(origins[i]), *_xyz(dirs[i]), 100.0, g, edges, offsets, slopes
        )
        if 0 <= tg < best:
            best, best_code = tg, gcode
        assert code[i] == best_code
        assert t[i] == pytest.approx(best, abs=1e-9) if math.isfinite(best) else math.isinf(t[i])


def test_azimuth_bins_change_nothing() -> None:
    rng = np.random.default_rng(8)
    buf = PrimitiveBuffer()
    for k in range(40):
        centre = rng.uniform(-15, 15, 3) * [1, 1, 0.1]
        buf.add_ellipsoid(
            centre, rng.uniform(-3, 3), (0.8, 0.5, 0.6), k, 0, 0.4, transp=0.3, depth=0.2
        )
    buf.add_convex(
        np.array([0.0, 0.0, -1.0]), 0.0, box_planes((20.0, 0.2, 0.5)), 20.1, 40, 0, 0.4
    )  # a long wall through the sensor's axis: in every bin
    arr = buf.arrays()
    g, edges, offsets, slopes = _scene_ground()
    origins, dirs = _fan(5000, rng, origin_jitter=0.4)
    bins = rc.build_azimuth_bins(arr.prim_par, 0.45, rc.N_AZIMUTH_BINS)
    everything = (
        np.array([0, len(arr.prim_type)], np.int64),
        np.arange(len(arr.prim_type), dtype=np.int32),
    )
    binned = _cast(arr, origins, dirs, bins, g, edges, offsets, slopes)
    brute = _cast(arr, origins, dirs, everything, g, edges, offsets, slopes)
    for a, b in zip(binned, brute, strict=True):
        np.testing.assert_array_equal(a, b)
    assert (binned[1] >= 0).sum() > 200


def test_transparency_passes_its_share_of_rays_deterministically() -> None:
    buf = PrimitiveBuffer()
    buf.add_convex(
        np.array([5.0, 0.0, 0.0]), 0.0, box_planes((0.05, 3.0, 3.0)), 3.1, 0, 0, 0.5, transp=0.3
    )
    arr = buf.arrays()
    g, edges, offsets, slopes = _scene_ground(bumps=False)
    g[rc.G_Z0] = -50.0  # no ground in reach
    n = 4000
    rng = np.random.default_rng(0)
    dirs = np.column_stack([np.ones(n), rng.uniform(-0.4, 0.4, n), rng.uniform(-0.4, 0.4, n)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.zeros((n, 3))
    bins = rc.build_azimuth_bins(arr.prim_par, 0.0, rc.N_AZIMUTH_BINS)
    t1, code1, _ = _cast(arr, origins, dirs, bins, g, edges, offsets, slopes, seed=5)
    t2, code2, _ = _cast(arr, origins, dirs, bins, g, edges, offsets, slopes, seed=5)
    np.testing.assert_array_equal(code1, code2)
    passed = np.mean(code1 == rc.HIT_NONE)
    assert passed == pytest.approx(0.3, abs=0.03)
    _, code3, _ = _cast(arr, origins, dirs, bins, g, edges, offsets, slopes, seed=6)
    assert np.any(code3 != code1)


def test_visibility_counts_the_occluded_share() -> None:
    # Target: a 2 m x 2 m wall at x = 10; occluder: a wall covering its left half at x = 5.
    buf = PrimitiveBuffer()
    buf.add_convex(np.array([10.0, 0.0, 0.0]), 0.0, box_planes((0.05, 1.0, 1.0)), 1.1, 0, 0, 0.5)
    buf.add_convex(np.array([5.0, 0.5, 0.0]), 0.0, box_planes((0.05, 0.5, 2.0)), 0.8, 1, 0, 0.5)
    arr = buf.arrays()
    g, edges, offsets, slopes = _scene_ground(bumps=False)
    g[rc.G_Z0] = -50.0
    ys, zs = np.meshgrid(np.linspace(-0.99, 0.99, 40), np.linspace(-0.99, 0.99, 40))
    targets_pts = np.column_stack([np.full(ys.size, 10.0), ys.ravel(), zs.ravel()])
    dirs = targets_pts / np.linalg.norm(targets_pts, axis=1, keepdims=True)
    origins = np.zeros_like(dirs)
    bins = rc.build_azimuth_bins(arr.prim_par, 0.0, rc.N_AZIMUTH_BINS)
    meets, sees = rc.cast_rays_visibility(
        origins,
        dirs,
        np.zeros(len(dirs), np.int32),
        100.0,
        np.arange(len(dirs)),
        arr.prim_type,
        arr.prim_par,
        arr.prim_obj,
        arr.plane_start,
        arr.plane_count,
        arr.planes,
        bins[0],
        bins[1],
        g,
        edges,
        offsets,
        slopes,
        0,
    )
    assert meets.all()
    # The occluder spans y in [0, 1] at x = 5, i.e. y in [0, 2] at x = 10: the left half.
    np.testing.assert_array_equal(sees, targets_pts[:, 1] < 0)


def test_hash_is_uniform_and_deterministic() -> None:
    vals = np.array([rc.hash01(i, 3, 11) for i in range(20000)])
    assert vals.min() >= 0.0 and vals.max() < 1.0
    hist, _ = np.histogram(vals, bins=10, range=(0, 1))
    assert np.all(np.abs(hist - 2000) < 200)
    assert rc.hash01(5, 3, 11) == rc.hash01(5, 3, 11) != rc.hash01(5, 4, 11)

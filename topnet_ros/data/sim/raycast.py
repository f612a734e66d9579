"""Exact ray casting against the simulator's scene: primitives, a ground surface and kerbs.

The scene is flat arrays (so numba can take them): every primitive has a type, a centre, a
yaw about z and a few shape numbers in ``prim_par``; convex polytopes add planes in
``planes``. Frame: the world frame of the scene, which is the velodyne frame of an unjittered
sensor (x forward, y left, z up, metres).

Primitive types (columns of ``prim_par`` in brackets):

- ``PRIM_CONVEX``: the intersection of half-spaces ``n . p <= d`` given in the primitive's
  local frame (centred at [cx cy cz], rotated by yaw about z): boxes, wedges, car bodies
  (an extruded side profile), tilted limbs.
- ``PRIM_ELLIPSOID``: semi-axes [a b c] along local x, y, z (heads, tree crowns, bushes).
- ``PRIM_VCYL``: vertical elliptic cylinder, radii [a b], half-height c (poles, trunks, legs).
- ``PRIM_HCYL``: cylinder with its axis along local y, radius a, half-length b (wheels).

``transp`` (0..1) is the chance that a ray passes a primitive without a return (foliage,
fences, glass); ``depth`` (0..1) places the return of a volumetric primitive at a random
depth of that fraction of its chord. Both draw from a hash of (ray id, primitive, seed), so a
scan is deterministic for a seed whatever the order the rays are cast in.

A ray's ground hit is exact: the ground height is ``z0 + gx x + gy y + curv / 2 * u^2`` (u
along the road) plus an offset per lateral band across the road (road halves, kerbs,
sidewalks), linear in the lateral coordinate (camber), with vertical kerb faces between
bands; a small smooth bump term is handled by a bracketed search between the two quadrics
that bound it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

PRIM_CONVEX = 0
PRIM_ELLIPSOID = 1
PRIM_VCYL = 2
PRIM_HCYL = 3

# Columns of prim_par.
P_CX, P_CY, P_CZ, P_COS, P_SIN, P_A, P_B, P_C, P_TRANSP, P_DEPTH, P_RADIUS = range(11)
N_PAR = 11

# Ground parameters (a float64 vector).
G_Z0, G_GX, G_GY, G_CURV, G_OX, G_OY, G_CPSI, G_SPSI = range(8)
G_BUMP = 8  # then pairs of bumps: amplitude, kx, ky, phase (two bumps)
N_GROUND = G_BUMP + 8

# Hit codes besides primitive indices (>= 0).
HIT_NONE = -1
HIT_GROUND_BASE = -2  # ground band b: HIT_GROUND_BASE - b
HIT_KERB_BASE = -100  # kerb face at band edge e: HIT_KERB_BASE - e

N_AZIMUTH_BINS = 2048
_TWO_PI = 2.0 * math.pi
_EPS = 1e-12


@numba.njit(cache=True, inline='always')
def hash01(a: int, b: int, seed: int) -> float:
    """A uniform number in [0, 1) from three integers (a 32-bit integer hash)."""
    h = (a * 0x9E3779B1 + b * 0x632BE5AB + seed * 0x2545F491) & 0xFFFFFFFF
    h = (((h >> 16) ^ h) * 0x45D9F3B) & 0xFFFFFFFF
    h = (((h >> 16) ^ h) * 0x45D9F3B) & 0xFFFFFFFF
    h = (h >> 16) ^ h
    return h / 4294967296.0


@numba.njit(cache=True, inline='always')
def _cylinder(su, sv, fu, fv, w, ew, half):
    """Entry and exit distance of a ray with a capped cylinder, and whether it enters by the side.

    The cross-section is scaled to the unit circle: (su, sv) is the ray's origin there and
    (fu, fv) its direction; w and ew are the origin and direction along the axis, ``half``
    the half-length. Returns (t_in, t_out, side); t_in > t_out means no intersection.
    """
    t_in = -1e30
    t_out = 1e30
    qa = fu * fu + fv * fv
    qb = 2.0 * (su * fu + sv * fv)
    qc = su * su + sv * sv - 1.0
    if qa < _EPS:  # along the axis: inside the circle or never
        if qc > 0.0:
            return 1.0, 0.0, True
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            return 1.0, 0.0, True
        root = math.sqrt(disc)
        t_in = (-qb - root) / (2.0 * qa)
        t_out = (-qb + root) / (2.0 * qa)
    side = True
    # The caps: the slab |w| <= half.
    if abs(ew) < _EPS:
        if abs(w) > half:
            return 1.0, 0.0, True
    else:
        t1 = (-half - w) / ew
        t2 = (half - w) / ew
        if t1 > t2:
            t1, t2 = t2, t1
        if t1 > t_in:
            t_in = t1
            side = False
        if t2 < t_out:
            t_out = t2
    return t_in, t_out, side


@numba.njit(cache=True)
def _intersect(k, ox, oy, oz, dx, dy, dz, prim_type, prim_par, plane_start, plane_count, planes):
    """Entry and exit distance of a ray with primitive k and the entry normal (world frame).

    Returns (t_in, t_out, nx, ny, nz); t_in > t_out means no intersection.
    """
    cx = prim_par[k, P_CX]
    cy = prim_par[k, P_CY]
    cz = prim_par[k, P_CZ]
    c = prim_par[k, P_COS]
    s = prim_par[k, P_SIN]
    # Into the primitive's frame: rotate by -yaw about z.
    px = ox - cx
    py = oy - cy
    lx = c * px + s * py
    ly = -s * px + c * py
    lz = oz - cz
    ex = c * dx + s * dy
    ey = -s * dx + c * dy
    ez = dz
    typ = prim_type[k]
    t_in = -1e30
    t_out = 1e30
    nlx = 0.0
    nly = 0.0
    nlz = 0.0
    if typ == PRIM_CONVEX:
        first = plane_start[k]
        for q in range(first, first + plane_count[k]):
            nx = planes[q, 0]
            ny = planes[q, 1]
            nz = planes[q, 2]
            den = nx * ex + ny * ey + nz * ez
            num = planes[q, 3] - (nx * lx + ny * ly + nz * lz)
            if abs(den) < _EPS:
                if num < 0.0:
                    return 1.0, 0.0, 0.0, 0.0, 0.0
                continue
            t = num / den
            if den < 0.0:
                if t > t_in:
                    t_in = t
                    nlx = nx
                    nly = ny
                    nlz = nz
            elif t < t_out:
                t_out = t
            if t_in > t_out:
                return 1.0, 0.0, 0.0, 0.0, 0.0
    elif typ == PRIM_ELLIPSOID:
        a = prim_par[k, P_A]
        b = prim_par[k, P_B]
        cc = prim_par[k, P_C]
        sx = lx / a
        sy = ly / b
        sz = lz / cc
        fx = ex / a
        fy = ey / b
        fz = ez / cc
        qa = fx * fx + fy * fy + fz * fz
        qb = 2.0 * (sx * fx + sy * fy + sz * fz)
        qc = sx * sx + sy * sy + sz * sz - 1.0
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0 or qa < _EPS:
            return 1.0, 0.0, 0.0, 0.0, 0.0
        root = math.sqrt(disc)
        t_in = (-qb - root) / (2.0 * qa)
        t_out = (-qb + root) / (2.0 * qa)
        hx = lx + t_in * ex
        hy = ly + t_in * ey
        hz = lz + t_in * ez
        nlx = hx / (a * a)
        nly = hy / (b * b)
        nlz = hz / (cc * cc)
    elif typ == PRIM_VCYL:
        a = prim_par[k, P_A]
        b = prim_par[k, P_B]
        t_in, t_out, side = _cylinder(lx / a, ly / b, ex / a, ey / b, lz, ez, prim_par[k, P_C])
        if t_in > t_out:
            return 1.0, 0.0, 0.0, 0.0, 0.0
        if side:
            nlx = (lx + t_in * ex) / (a * a)
            nly = (ly + t_in * ey) / (b * b)
        else:
            nlz = -1.0 if ez > 0.0 else 1.0
    else:  # PRIM_HCYL, axis along local y
        r = prim_par[k, P_A]
        t_in, t_out, side = _cylinder(lx / r, lz / r, ex / r, ez / r, ly, ey, prim_par[k, P_B])
        if t_in > t_out:
            return 1.0, 0.0, 0.0, 0.0, 0.0
        if side:
            nlx = lx + t_in * ex
            nlz = lz + t_in * ez
        else:
            nly = -1.0 if ey > 0.0 else 1.0
    # Back to the world frame.
    nx = c * nlx - s * nly
    ny = s * nlx + c * nly
    norm = math.sqrt(nx * nx + ny * ny + nlz * nlz)
    if norm > 0.0:
        nx /= norm
        ny /= norm
        nlz /= norm
    return t_in, t_out, nx, ny, nlz


@numba.njit(cache=True)
def _ground_height(x, y, ground):
    """Base ground height (without band offsets) at (x, y), world frame."""
    u = ground[G_CPSI] * (x - ground[G_OX]) + ground[G_SPSI] * (y - ground[G_OY])
    z = ground[G_Z0] + ground[G_GX] * x + ground[G_GY] * y + 0.5 * ground[G_CURV] * u * u
    for j in range(2):
        o = G_BUMP + 4 * j
        z += ground[o] * math.sin(ground[o + 1] * x + ground[o + 2] * y + ground[o + 3])
    return z


@numba.njit(cache=True)
def _quadric_first(ox, oy, oz, dx, dy, dz, ta, off, off_t, ground):
    """First t >= ta where the ray is at or below base ground + off + off_t * t; -1 if never."""
    cpsi = ground[G_CPSI]
    spsi = ground[G_SPSI]
    u0 = cpsi * (ox - ground[G_OX]) + spsi * (oy - ground[G_OY])
    u1 = cpsi * dx + spsi * dy
    k = ground[G_CURV]
    # f(t) = ray z - ground z = qa t^2 + qb t + qc, positive above the ground.
    qa = -0.5 * k * u1 * u1
    qb = dz - ground[G_GX] * dx - ground[G_GY] * dy - k * u0 * u1 - off_t
    qc = oz - ground[G_Z0] - ground[G_GX] * ox - ground[G_GY] * oy - 0.5 * k * u0 * u0 - off
    if qa * ta * ta + qb * ta + qc <= 0.0:
        return ta
    if abs(qa) < 1e-14:
        if qb < -_EPS:
            return -qc / qb
        return -1.0
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        return -1.0
    root = math.sqrt(disc)
    # Numerically stable pair of roots.
    qq = -0.5 * (qb + math.copysign(root, qb))
    r1 = qq / qa
    r2 = qc / qq if qq != 0.0 else r1
    if r1 > r2:
        r1, r2 = r2, r1
    if r1 >= ta:
        return r1
    if r2 >= ta:
        return r2
    return -1.0


@numba.njit(cache=True)
def _ground_segment(ox, oy, oz, dx, dy, dz, ta, tb, off, off_t, ground):
    """First crossing of the ray below ground + off + off_t * t within [ta, tb]; -1 if none.

    Without bumps the quadric is solved exactly. With bumps of total amplitude A the
    crossing lies between the ray's first contacts with base + off + A and base + off - A;
    that bracket is searched in steps of a tenth of the shortest bump wavelength for the
    first sign change, which is then refined by false position (Illinois) to 1e-9 m in height.
    """
    amp = abs(ground[G_BUMP]) + abs(ground[G_BUMP + 4])
    if amp == 0.0:
        t = _quadric_first(ox, oy, oz, dx, dy, dz, ta, off, off_t, ground)
        return t if 0.0 <= t <= tb else -1.0
    t_lo = _quadric_first(ox, oy, oz, dx, dy, dz, ta, off + amp, off_t, ground)
    if t_lo < 0.0 or t_lo > tb:
        return -1.0
    t_hi = _quadric_first(ox, oy, oz, dx, dy, dz, t_lo, off - amp, off_t, ground)
    if t_hi < 0.0 or t_hi > tb:
        t_hi = tb
    kmax = 1e-9
    for j in range(2):
        o = G_BUMP + 4 * j
        kmax = max(kmax, math.hypot(ground[o + 1], ground[o + 2]))
    step = 0.2 * math.pi / kmax
    prev = t_lo
    t = t_lo
    while True:
        h = oz + t * dz - _ground_height(ox + t * dx, oy + t * dy, ground) - off - off_t * t
        if h <= 0.0:
            break
        if t >= t_hi:
            return -1.0
        prev = t
        t = min(t + step, t_hi)
    if t == prev or h == 0.0:
        return t
    # Illinois false position on [prev, t]: h(prev) > 0 >= h(t).
    a = prev
    fa = oz + a * dz - _ground_height(ox + a * dx, oy + a * dy, ground) - off - off_t * a
    b = t
    fb = h
    side = 0
    c = b
    for _ in range(60):
        c = (a * fb - b * fa) / (fb - fa)
        fc = oz + c * dz - _ground_height(ox + c * dx, oy + c * dy, ground) - off - off_t * c
        if abs(fc) < 1e-9 or b - a < 1e-7:
            break
        if fc > 0.0:
            a = c
            fa = fc
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b = c
            fb = fc
            if side == 1:
                fa *= 0.5
            side = 1
    return c


@numba.njit(cache=True)
def _ground_hit(ox, oy, oz, dx, dy, dz, t_max, ground, band_edges, band_offsets, band_slopes):
    """First hit of a ray with the banded ground; (t, code, nx, ny, nz), t < 0 if none.

    Band b raises the ground by ``band_offsets[b] + band_slopes[b] * lat`` (lat: lateral
    road coordinate), so a band can lean across the road (camber).
    """
    cpsi = ground[G_CPSI]
    spsi = ground[G_SPSI]
    lat0 = -spsi * (ox - ground[G_OX]) + cpsi * (oy - ground[G_OY])
    lat1 = -spsi * dx + cpsi * dy
    n_edges = band_edges.shape[0]
    band = 0
    while band < n_edges and lat0 >= band_edges[band]:
        band += 1
    ta = 0.0
    while True:
        # The next band edge the ray crosses (lateral coordinate is linear in t).
        if lat1 > _EPS and band < n_edges:
            nxt = band
            tb = (band_edges[band] - lat0) / lat1
            new_band = band + 1
        elif lat1 < -_EPS and band > 0:
            nxt = band - 1
            tb = (band_edges[band - 1] - lat0) / lat1
            new_band = band - 1
        else:
            nxt = -1
            tb = t_max
            new_band = band
        if tb > t_max:
            tb = t_max
            nxt = -1
        # The band's offset along the ray: linear in t because lat is.
        slope = band_slopes[band]
        off = band_offsets[band] + slope * lat0
        t = _ground_segment(ox, oy, oz, dx, dy, dz, ta, tb, off, slope * lat1, ground)
        if t >= 0.0:
            # Surface normal of the base quadric (bumps are too small to matter for it).
            x = ox + t * dx
            y = oy + t * dy
            u = cpsi * (x - ground[G_OX]) + spsi * (y - ground[G_OY])
            gxx = ground[G_GX] + ground[G_CURV] * u * cpsi - slope * spsi
            gyy = ground[G_GY] + ground[G_CURV] * u * spsi + slope * cpsi
            norm = math.sqrt(gxx * gxx + gyy * gyy + 1.0)
            return t, HIT_GROUND_BASE - band, -gxx / norm, -gyy / norm, 1.0 / norm
        if nxt < 0:
            return -1.0, HIT_NONE, 0.0, 0.0, 0.0
        # At the band edge: does the ray run into the face of a raised band?
        x = ox + tb * dx
        y = oy + tb * dy
        z_ray = oz + tb * dz
        lat_e = lat0 + lat1 * tb
        new_off = band_offsets[new_band] + band_slopes[new_band] * lat_e
        if z_ray < _ground_height(x, y, ground) + new_off:
            sign = -1.0 if lat1 > 0.0 else 1.0
            return tb, HIT_KERB_BASE - nxt, -spsi * sign, cpsi * sign, 0.0
        band = new_band
        ta = tb


@numba.njit(cache=True)
def build_azimuth_bins(prim_par, pad, n_bins):
    """Bins of ray azimuth [-pi, pi) listing every primitive a ray in that bin may hit.

    A primitive is a disc of radius ``P_RADIUS`` (+ ``pad``, the largest horizontal distance
    of any ray origin from the z axis) around its centre in the x-y plane; a ray from within
    ``pad`` of the axis can only meet it inside the disc's azimuth span seen from the axis.

    Returns (bin_start (n_bins + 1,) int64, bin_items (M,) int32): CSR lists.
    """
    n = prim_par.shape[0]
    width = _TWO_PI / n_bins
    lo = np.empty(n, np.int64)
    cnt = np.empty(n, np.int64)
    for k in range(n):
        cx = prim_par[k, P_CX]
        cy = prim_par[k, P_CY]
        r = prim_par[k, P_RADIUS] + pad
        dist = math.sqrt(cx * cx + cy * cy)
        if dist <= r:
            lo[k] = 0
            cnt[k] = n_bins
            continue
        half = math.asin(r / dist)
        az = math.atan2(cy, cx)
        b0 = int(math.floor((az - half + math.pi) / width))
        b1 = int(math.floor((az + half + math.pi) / width))
        lo[k] = b0
        cnt[k] = min(b1 - b0 + 1, n_bins)
    counts = np.zeros(n_bins + 1, np.int64)
    for k in range(n):
        for j in range(cnt[k]):
            counts[(lo[k] + j) % n_bins + 1] += 1
    for b in range(n_bins):
        counts[b + 1] += counts[b]
    items = np.empty(counts[n_bins], np.int32)
    fill = counts[:n_bins].copy()
    for k in range(n):
        for j in range(cnt[k]):
            b = (lo[k] + j) % n_bins
            items[fill[b]] = k
            fill[b] += 1
    return counts, items


@numba.njit(cache=True)
def _cast_one(
    i,
    ox,
    oy,
    oz,
    dx,
    dy,
    dz,
    t_max,
    ray_id,
    target,
    prim_type,
    prim_par,
    prim_obj,
    plane_start,
    plane_count,
    planes,
    bin_start,
    bin_items,
    ground,
    band_edges,
    band_offsets,
    band_slopes,
    use_ground,
    seed,
):
    """Nearest hit of one ray; also the nearest hit on object ``target`` (if >= 0)."""
    n_bins = bin_start.shape[0] - 1
    best_t = t_max
    best_code = HIT_NONE
    bnx = 0.0
    bny = 0.0
    bnz = 0.0
    target_t = np.inf
    az = math.atan2(dy, dx)
    b = int((az + math.pi) / (_TWO_PI / n_bins))
    if b >= n_bins:
        b = n_bins - 1
    for j in range(bin_start[b], bin_start[b + 1]):
        k = bin_items[j]
        t_in, t_out, nx, ny, nz = _intersect(
            k, ox, oy, oz, dx, dy, dz, prim_type, prim_par, plane_start, plane_count, planes
        )
        if t_in > t_out or t_out <= 0.0 or t_in <= 0.0:
            continue
        own = target >= 0 and prim_obj[k] == target
        if own and t_in < target_t:
            target_t = t_in
        if t_in >= best_t:
            continue
        transp = prim_par[k, P_TRANSP]
        # A camera sees the target's own glass or spokes as the target.
        if transp > 0.0 and not own and hash01(ray_id, k, seed) < transp:
            continue
        t_hit = t_in
        depth = prim_par[k, P_DEPTH]
        if depth > 0.0:
            t_hit = t_in + depth * hash01(ray_id, k, seed + 7919) * (t_out - t_in)
        if t_hit < best_t:
            best_t = t_hit
            best_code = k
            bnx = nx
            bny = ny
            bnz = nz
    if use_ground:
        tg, code, gx, gy, gz = _ground_hit(
            ox, oy, oz, dx, dy, dz, best_t, ground, band_edges, band_offsets, band_slopes
        )
        if tg >= 0.0 and tg < best_t:
            best_t = tg
            best_code = code
            bnx = gx
            bny = gy
            bnz = gz
    if best_code == HIT_NONE:
        best_t = np.inf
    cos_inc = abs(bnx * dx + bny * dy + bnz * dz)
    return best_t, best_code, cos_inc, target_t


@numba.njit(cache=True)
def cast_rays(
    origins,
    dirs,
    t_max,
    ray_ids,
    prim_type,
    prim_par,
    prim_obj,
    plane_start,
    plane_count,
    planes,
    bin_start,
    bin_items,
    ground,
    band_edges,
    band_offsets,
    band_slopes,
    seed,
):
    """First hit of each ray with the scene.

    Args:
        origins: (N, 3) float64 ray origins, world frame, m.
        dirs: (N, 3) float64 unit directions.
        t_max: farthest distance looked at, m.
        ray_ids: (N,) int64 ids that key the transparency hash (stable per sensor slot).

    Returns:
        t (N,) float64 distance to the hit (inf where none), code (N,) int32 (primitive index,
        or a HIT_* code), cos_inc (N,) float64 |cos| of the incidence angle.
    """
    n = origins.shape[0]
    out_t = np.empty(n, np.float64)
    out_code = np.empty(n, np.int32)
    out_cos = np.empty(n, np.float64)
    for i in range(n):
        t, code, cos_inc, _ = _cast_one(
            i,
            origins[i, 0],
            origins[i, 1],
            origins[i, 2],
            dirs[i, 0],
            dirs[i, 1],
            dirs[i, 2],
            t_max,
            ray_ids[i],
            -1,
            prim_type,
            prim_par,
            prim_obj,
            plane_start,
            plane_count,
            planes,
            bin_start,
            bin_items,
            ground,
            band_edges,
            band_offsets,
            band_slopes,
            True,
            seed,
        )
        out_t[i] = t
        out_code[i] = code
        out_cos[i] = cos_inc
    return out_t, out_code, out_cos


@numba.njit(cache=True)
def cast_rays_visibility(
    origins,
    dirs,
    targets,
    t_max,
    ray_ids,
    prim_type,
    prim_par,
    prim_obj,
    plane_start,
    plane_count,
    planes,
    bin_start,
    bin_items,
    ground,
    band_edges,
    band_offsets,
    band_slopes,
    seed,
):
    """For each ray, whether it meets object ``targets[i]`` and whether it sees it first.

    Returns:
        meets (N,) bool: the ray crosses one of the target's primitives (alone in the scene).
        sees (N,) bool: the nearest hit in the whole scene is on the target.
    """
    n = origins.shape[0]
    meets = np.zeros(n, np.bool_)
    sees = np.zeros(n, np.bool_)
    for i in range(n):
        t, code, _, t_target = _cast_one(
            i,
            origins[i, 0],
            origins[i, 1],
            origins[i, 2],
            dirs[i, 0],
            dirs[i, 1],
            dirs[i, 2],
            t_max,
            ray_ids[i],
            targets[i],
            prim_type,
            prim_par,
            prim_obj,
            plane_start,
            plane_count,
            planes,
            bin_start,
            bin_items,
            ground,
            band_edges,
            band_offsets,
            band_slopes,
            True,
            seed,
        )
        if t_target < np.inf:
            meets[i] = True
            if code >= 0 and prim_obj[code] == targets[i]:
                sees[i] = True
    return meets, sees

"""Ray casting on the grid: observations and path length per cell (paper, section 3.2).

Every point that survives the field-of-view crop casts one ray from the sensor origin
``(ox, oy)`` to the point. The ray is clipped to the grid rectangle with the slab method
(Kay and Kajiya) and walked cell by cell with the Amanatides-Woo traversal. Per cell:

- ``observations``: the number of rays that pass through the cell with a positive length
  inside it, or end in it. A ray that only touches a cell at a corner (zero length inside)
  does not observe it; the cell a ray ends in is always observed, so
  ``observations >= detections`` everywhere.
- ``path_length``: the summed length of the ray pieces inside the cell (m); the ray that
  ends in a cell adds only the part up to its end point.

Decisions:

- **2D lengths.** Path lengths are measured in the x-y plane, the plane of the map: a cell
  is a column without vertical extent, and the decay rate is then hits per metre of ground
  crossed, the same for a beam at -25 degrees as for one at 0 degrees. A 3D length would
  scale each ray by ``1 / cos(elevation)`` (up to 10 % for KITTI's lowest beams) and so
  make the decay rate of a cell depend on which beams cross it rather than on what is in it.
  The z coordinate of a point plays no part in the traversal.
- **Rays to points outside the grid** still count in every cell they cross before leaving
  the grid (free space is evidence too); they end nowhere in it.
- **Ties.** A point's own cell is found with the same ``floor((x - x_min) / cell)`` as the
  point layers, so the ray ends in the cell that holds its detection. A point exactly on a
  cell boundary belongs to the upper cell (floor), so a ray that stops at that boundary
  observes the upper cell with zero length. A ray along a grid line (the sensor on a cell
  border) belongs to the cell above / to the left of the line, again by floor.
- **Zero-length pieces.** A piece shorter than ``MIN_PIECE_M`` (1 nm) counts as zero, so
  that which neighbour of a grid line "sees" a ray never hinges on the last bit of a float.
- **Exactness.** All geometry is float64. Each crossing parameter is computed directly as
  ``t = (x_min + k * cell - ox) * (1 / dx)`` rather than by accumulating ``tDelta``, so no
  error builds up along a long ray and the result is reproducible by a plain reference.

The kernel accumulates into a caller-owned array, so a scan costs no fresh grid memory.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from topnet_ros.config import GridSpec

# Pieces of ray shorter than this (m) neither observe a cell nor add length: a ray through a
# cell corner, or a sliver created by rounding where a point lies on a grid line.
MIN_PIECE_M = 1e-9


def cast_rays(
    points: np.ndarray,
    mask: np.ndarray,
    spec: GridSpec,
    rays: np.ndarray,
    origin_xy: tuple[float, float] = (0.0, 0.0),
) -> None:
    """Add the rays from ``origin_xy`` to ``points[mask]`` into ``rays`` (in place).

    Args:
        points: (N, >=2) float32, x y ... in the sensor frame (m); only x and y are used.
        mask: (N,) bool, which points cast a ray.
        spec: the grid.
        rays: (rows, cols, 2) float64 C-contiguous accumulator: ``[..., 0]`` observations
            (counts, exact as float64), ``[..., 1]`` path length (m). Interleaved so that a
            step of the walk touches one cache line.
        origin_xy: ray origin (m), in the sensor frame.
    """
    _cast_rays(
        points,
        mask,
        float(origin_xy[0]),
        float(origin_xy[1]),
        spec.x_range[0],
        spec.y_range[0],
        spec.x_range[1],
        spec.y_range[1],
        spec.cell_size,
        spec.rows,
        spec.cols,
        rays.reshape(-1),
    )


@numba.njit(cache=True, nogil=True, inline='always')
def _entry_index(u, d, n):  # pragma: no cover
    # The cell a ray with direction sign d occupies just after coordinate u (in cells).
    if d < 0.0:
        k = math.ceil(u) - 1
    else:
        k = math.floor(u)
    return min(max(k, 0), n - 1)


@numba.njit(cache=True, nogil=True, inline='always')
def _exit_index(u, d, n):  # pragma: no cover
    # The cell a ray with direction sign d occupies just before coordinate u (in cells).
    if d > 0.0:
        k = math.ceil(u) - 1
    else:
        k = math.floor(u)
    return min(max(k, 0), n - 1)


@numba.njit(cache=True, nogil=True)
def _cast_rays(
    points, mask, ox, oy, x_min, y_min, x_max, y_max, cell, rows, cols, acc
):  # pragma: no cover
    # acc: flat (rows * cols * 2,) float64, [2 k] count and [2 k + 1] length of cell k.
    for r in range(points.shape[0]):
        if not mask[r]:
            continue
        x1 = np.float64(points[r, 0])
        y1 = np.float64(points[r, 1])
        dx = x1 - ox
        dy = y1 - oy
        # End cell by the point-layer convention (the cell that holds this ray's detection).
        fi = math.floor((x1 - x_min) / cell)
        fj = math.floor((y1 - y_min) / cell)
        end_in = 0 <= fi < rows and 0 <= fj < cols

        # Slab clip of the segment t in [0, 1] to the grid rectangle.
        t0 = 0.0
        t1 = 1.0
        inv_dx = 0.0
        inv_dy = 0.0
        if dx != 0.0:
            inv_dx = 1.0 / dx
            ta = (x_min - ox) * inv_dx
            tb = (x_max - ox) * inv_dx
            t0 = max(t0, min(ta, tb))
            t1 = min(t1, max(ta, tb))
        elif not (x_min <= ox < x_max):
            t1 = -1.0
        if dy != 0.0:
            inv_dy = 1.0 / dy
            ta = (y_min - oy) * inv_dy
            tb = (y_max - oy) * inv_dy
            t0 = max(t0, min(ta, tb))
            t1 = min(t1, max(ta, tb))
        elif not (y_min <= oy < y_max):
            t1 = -1.0
        if not t0 < t1:
            if end_in:  # the ray reaches the grid only at its end point (on the border)
                acc[2 * (fi * cols + fj)] += 1.0
            continue
        length = math.sqrt(dx * dx + dy * dy)

        # First and last cell. Division (not a multiplied inverse) so that a ray with
        # dx == 0 sits in exactly the column its end point is binned into.
        i = _entry_index((ox + t0 * dx - x_min) / cell, dx, rows)
        j = _entry_index((oy + t0 * dy - y_min) / cell, dy, cols)
        if end_in:
            li = fi
            lj = fj
        else:
            li = _exit_index((ox + t1 * dx - x_min) / cell, dx, rows)
            lj = _exit_index((oy + t1 * dy - y_min) / cell, dy, cols)
        # The walk moves monotonically towards the last cell; rounding must not reverse it.
        li = max(li, i) if dx > 0.0 else (min(li, i) if dx < 0.0 else i)
        lj = max(lj, j) if dy > 0.0 else (min(lj, j) if dy < 0.0 else j)
        missed_end = end_in and (li != fi or lj != fj)
        si = 1 if dx > 0.0 else -1
        sj = 1 if dy > 0.0 else -1
        bi = 1 if dx > 0.0 else 0  # the next x line of cell i is line i + bi
        bj = 1 if dy > 0.0 else 0
        nx = abs(li - i)  # steps left along x and y: the walk takes exactly nx + ny
        ny = abs(lj - j)
        # Parameters where the ray leaves the current cell through its next x / y line; inf
        # once that axis has no step left, so the comparison below never overshoots.
        # The next x / y grid line as a float counter: the same value as (i + bi) * cell,
        # without an integer conversion a step.
        gx = np.float64(i + bi)
        gy = np.float64(j + bj)
        fsi = np.float64(si)
        fsj = np.float64(sj)
        tx = (x_min + gx * cell - ox) * inv_dx if nx > 0 else np.inf
        ty = (y_min + gy * cell - oy) * inv_dy if ny > 0 else np.inf
        # Unsigned flat indices: numba then skips its negative-index wrap-around on each of
        # the four accesses a step (a negative stride wraps modulo 2**64 and stays exact).
        k = np.uint64(2 * (i * cols + j))
        kx = np.uint64(2 * si * cols)
        ky = np.uint64(2 * sj)
        one = np.uint64(1)
        t = t0
        for _ in range(nx + ny):
            # x first on a tie: the corner cell then gets zero length.
            if tx <= ty:
                tn = min(max(tx, t), t1)
                piece = (tn - t) * length
                if piece > MIN_PIECE_M:
                    acc[k] += 1.0
                    acc[k + one] += piece
                t = tn
                k += kx
                gx += fsi
                nx -= 1
                tx = (x_min + gx * cell - ox) * inv_dx if nx > 0 else np.inf
            else:
                tn = min(max(ty, t), t1)
                piece = (tn - t) * length
                if piece > MIN_PIECE_M:
                    acc[k] += 1.0
                    acc[k + one] += piece
                t = tn
                k += ky
                gy += fsj
                ny -= 1
                ty = (y_min + gy * cell - oy) * inv_dy if ny > 0 else np.inf
        # The last cell: the rest of the ray inside the grid; observed anyway if it ends here.
        piece = (t1 - t) * length
        if piece > MIN_PIECE_M:
            acc[k] += 1.0
            acc[k + one] += piece
        elif end_in and not missed_end:
            acc[k] += 1.0
        if missed_end:  # rounding put the end cell off the walk: it is observed all the same
            acc[2 * (fi * cols + fj)] += 1.0

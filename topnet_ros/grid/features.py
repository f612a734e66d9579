"""Cell features: points -> the multi-layer GridMap of the paper (section 3.2).

``build_grid`` runs the whole gridding stage: field-of-view crop (fov.py), optional ground
removal (ground.py, when the feature set asks for it), ray casting (raycast.py) and the
per-cell reductions here. Every layer is computed whatever the feature set, so a GridMap
is also a map product (an F2 grid includes path_length and observations).

Layers, all (rows, cols) float32, and their value in a cell no point / no ray reached:

========================  ============================================  ===============
layer                     value                                         empty cell
========================  ============================================  ===============
``intensity``             mean reflectance of the cell's points         0
``z_min``, ``z_max``      lowest / highest z of the cell's points (m,   NaN (no point,
                          sensor frame)                                 no height)
``detections``            number of points in the cell                  0
``observations``          rays that cross or end in the cell            0
``path_length``           summed 2D ray length inside the cell (m)      0
``decay_rate``            detections / path_length (1/m)                0, observed False
========================  ============================================  ===============

NaN heights make "no data" impossible to mistake for a real height (z = 0 is 1.73 m above
a KITTI road); consumers use ``np.nanmin``/``np.nanmax`` or ``detections > 0``. The network
never sees NaN: ``to_tensor`` maps empty cells to 0 (normalisation in FeatureSet's docs).

Points and rays: a point belongs to cell ``floor((x - x_min) / cell)`` along x (rows) and
likewise along y (columns), computed in float64; points outside the grid add to no point
layer but their rays still cross it. For F1* (ground removed) the point layers use only the
non-ground points, while rays come from *all* points in the field of view, ground included
(``FeatureSet.ground_rays``): a ray that ends on the road is the evidence that the space
above the road is free, so without it the observations layer would mark the road in front
of the car as unobserved and degrade into a copy of the detections. Ground points are thus
observations without detections, and the decay rate over the road is ~0, as free space
should be.

Decay rate (Schaefer et al. 2017): the plain ratio of hits to path length. Where a few
rays end just inside a cell, the estimate is large (a hit after a short path); where no
length was travelled at all (a ray ending exactly on the cell's border) it is
``detections / MIN_PIECE_M``. The tensor's ``1 - exp(-lambda * cell_size)`` saturates both.

Memory: the accumulators (per grid shape) are kept between calls and reset by the same pass
that reads them; the output layers are fresh arrays unless ``out=`` hands back an earlier
GridMap to overwrite (fresh pages cost 2-4 ms a scan at 0.10 m on this machine).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from topnet_ros.config import GRID_LAYERS, FeatureSet, GridSpec, feature_set
from topnet_ros.errors import ConfigError, DataError
from topnet_ros.grid.fov import AngleFov, FovCrop, fov_mask
from topnet_ros.grid.ground import GroundFit, above_plane_mask, fit_ground_plane
from topnet_ros.grid.raycast import MIN_PIECE_M, cast_rays
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

DEFAULT_FOV: FovCrop = AngleFov()  # the KITTI camera's horizontal view, about +x


@dataclass
class GridMap:
    """One scan as a multi-layer top-view grid.

    Attributes:
        spec: the grid.
        features: the feature set it was built for (decides ground removal and to_tensor).
        layers: every layer of ``GRID_LAYERS``: name -> (rows, cols) float32 (module docs).
        observed: (rows, cols) bool, True where at least one ray reached the cell.
        ground_plane: (a, b, c, d) of the plane the ground was removed against (fitted or
            the nominal fallback, see ``ground_fit``); None when the feature set keeps ground.
        ground_fit: details of the ground fit, or None.
        sensor_height: sensor height above the ground (m); heights normalise against it.
        origin_xy: the ray origin (m, sensor frame).
        points_in_fov: points that survived the field-of-view crop (rays cast, before ground
            removal, for ``ground_rays``).
        ground_points: points of the crop removed as ground (0 without ground removal).
    """

    spec: GridSpec
    features: FeatureSet
    layers: dict[str, np.ndarray]
    observed: np.ndarray
    ground_plane: tuple[float, float, float, float] | None = None
    ground_fit: GroundFit | None = None
    sensor_height: float = KITTI_SENSOR_HEIGHT_M
    origin_xy: tuple[float, float] = (0.0, 0.0)
    points_in_fov: int = 0
    ground_points: int = 0

    def to_tensor(self, out: np.ndarray | None = None) -> np.ndarray:
        """The normalised network input.

        Args:
            out: optional (C, rows, cols) float32 C-contiguous array to write into.

        Returns:
            (C, rows, cols) float32 in [0, 1], C = ``len(features.layers)``, channels in
            ``features.layers`` order.
        """
        return layers_to_tensor(self.layers, self.features, self.spec, self.sensor_height, out=out)


def layers_to_tensor(
    layers: dict[str, np.ndarray],
    features: FeatureSet,
    spec: GridSpec,
    sensor_height: float = KITTI_SENSOR_HEIGHT_M,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Normalise grid layers into a network tensor (the rules are in FeatureSet's docs).

    Args:
        layers: name -> (rows, cols) float32, at least ``features.layers``.
        features: the feature set (channel order and constants).
        spec: the grid (cell size for path_length and decay_rate).
        sensor_height: m above ground; heights become ``z + sensor_height``.
        out: optional (C, rows, cols) float32 C-contiguous destination.

    Returns:
        (C, rows, cols) float32 in [0, 1].
    """
    shape = (features.channels, spec.rows, spec.cols)
    if out is None:
        out = np.empty(shape, dtype=np.float32)
    elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise DataError(f'to_tensor: out must be C-contiguous float32 {shape}, got {out.shape}')
    no_table = _count_table(1.0)
    for c, name in enumerate(features.layers):
        src = layers.get(name)
        if src is None or src.shape != spec.shape:
            got = None if src is None else src.shape
            raise DataError(f'to_tensor: layer {name!r} missing or not {spec.shape} (got {got})')
        src = np.ascontiguousarray(src, dtype=np.float32)
        if name == 'intensity':
            _normalise(src, _LINEAR, 1.0 / features.intensity_max, 0.0, no_table, out[c])
        elif name in ('z_min', 'z_max'):
            lo, hi = features.height_range_m
            scale = 1.0 / (hi - lo)
            _normalise(src, _LINEAR, scale, (sensor_height - lo) * scale, no_table, out[c])
        elif name in ('detections', 'observations'):
            table = _count_table(getattr(features, f'{name}_max'))
            _normalise(src, _COUNT, 0.0, 0.0, table, out[c])
        elif name == 'path_length':
            scale = 1.0 / math.log1p(features.observations_max)
            _normalise(src, _LOG, 1.0 / spec.cell_size, scale, no_table, out[c])
        else:  # decay_rate
            _normalise(src, _DECAY, spec.cell_size, 0.0, no_table, out[c])
    return out


def build_grid(
    points: np.ndarray,
    spec: GridSpec,
    features: str | FeatureSet = 'F1',
    *,
    fov: FovCrop | None = DEFAULT_FOV,
    sensor_height: float = KITTI_SENSOR_HEIGHT_M,
    origin_xy: tuple[float, float] = (0.0, 0.0),
    out: GridMap | None = None,
) -> GridMap:
    """Points -> GridMap: FoV crop, ground removal (F1*), ray casting, cell features.

    Args:
        points: (N, 4) float32 [x y z intensity] in the sensor frame (m; intensity in [0, 1]
            for the tensor's sake). N may be 0. NaN or inf are an error: drop them first.
        spec: the grid.
        features: a FeatureSet or its name ('F1', 'F2', 'F3', 'F1*' / 'F1star').
        fov: AngleFov (live clouds; default the KITTI camera's -40..41 degrees), ImageFov
            (KITTI frames, from the calibration), or None (no crop, 360 degrees).
        sensor_height: sensor height above the ground (m): seeds the ground fit and is the
            zero of the tensor's heights.
        origin_xy: where rays start (m, sensor frame).
        out: a GridMap of the same spec to overwrite and return, so that a stream of scans
            reuses its layer memory (fresh pages cost 2-4 ms a scan at 0.10 m). Its old
            contents are gone afterwards.

    Returns:
        The GridMap (``out`` itself when given).

    Raises:
        DataError: (a ValueError) bad points: not an array, wrong shape or dtype, NaN/inf.
        ConfigError: (a ValueError) bad spec, feature set, fov, sensor height or origin.
    """
    features = feature_set(features)
    if not isinstance(spec, GridSpec):
        raise ConfigError(f'build_grid: spec must be a GridSpec, got {type(spec).__name__}')
    points = _checked_points(points)
    try:
        height = float(sensor_height)
    except (TypeError, ValueError):
        height = math.nan
    if not math.isfinite(height):
        raise ConfigError(
            f'build_grid: sensor_height must be a finite number of m, got {sensor_height!r}'
        )
    sensor_height = height
    origin = _checked_origin(origin_xy)

    in_fov = fov_mask(points, fov)
    if in_fov is None:
        in_fov = np.ones(points.shape[0], dtype=np.bool_)
    points_in_fov = int(np.count_nonzero(in_fov))
    ray_mask = in_fov
    point_mask = in_fov
    fit = None
    ground_points = 0
    if features.remove_ground:
        fit = fit_ground_plane(points[in_fov, :3], sensor_height)
        point_mask = above_plane_mask(points, fit.plane, features.ground_clearance_m, in_fov)
        ground_points = points_in_fov - int(np.count_nonzero(point_mask))
        if not features.ground_rays:
            ray_mask = point_mask

    layers, observed = _output_arrays(spec, out)
    with _scratch(spec.shape) as work:
        reduce_points(
            points, point_mask, spec, work.detections, work.intensity_sum, work.z_min, work.z_max
        )
        cast_rays(points, ray_mask, spec, work.rays, origin)
        _finalise(
            work.detections,
            work.intensity_sum,
            work.z_min,
            work.z_max,
            work.rays,
            layers['intensity'],
            layers['z_min'],
            layers['z_max'],
            layers['detections'],
            layers['observations'],
            layers['path_length'],
            layers['decay_rate'],
            observed,
        )
    result = GridMap(
        spec=spec,
        features=features,
        layers=layers,
        observed=observed,
        ground_plane=None if fit is None else fit.plane,
        ground_fit=fit,
        sensor_height=sensor_height,
        origin_xy=origin,
        points_in_fov=points_in_fov,
        ground_points=ground_points,
    )
    if out is None:
        return result
    out.__dict__.update(result.__dict__)
    return out


def _output_arrays(
    spec: GridSpec, out: GridMap | None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The layer arrays to write: fresh, or those of ``out`` where they fit."""
    if out is not None and not (isinstance(out, GridMap) and out.spec.shape == spec.shape):
        raise ConfigError(f'build_grid: out must be a GridMap of shape {spec.shape}')
    old = {} if out is None else out.layers
    layers = {name: _reusable(old.get(name), spec.shape, np.float32) for name in GRID_LAYERS}
    return layers, _reusable(None if out is None else out.observed, spec.shape, np.bool_)


def _reusable(array: np.ndarray | None, shape: tuple[int, int], dtype: type) -> np.ndarray:
    if (
        isinstance(array, np.ndarray)
        and array.shape == shape
        and array.dtype == dtype
        and array.flags.c_contiguous
        and array.flags.writeable
    ):
        return array
    return np.empty(shape, dtype=dtype)


def reduce_points(
    points: np.ndarray,
    mask: np.ndarray,
    spec: GridSpec,
    detections: np.ndarray,
    intensity_sum: np.ndarray,
    z_min: np.ndarray,
    z_max: np.ndarray,
) -> None:
    """Add ``points[mask]`` into the point accumulators (in place).

    Args:
        points: (N, 4) float32 [x y z intensity], sensor frame (m).
        mask: (N,) bool, which points count.
        spec: the grid.
        detections: (rows, cols) int32 point counts.
        intensity_sum: (rows, cols) float64 summed intensity.
        z_min: (rows, cols) float32 running minimum z (start at +inf).
        z_max: (rows, cols) float32 running maximum z (start at -inf).
    """
    _reduce_points(
        points,
        mask,
        spec.x_range[0],
        spec.y_range[0],
        spec.cell_size,
        spec.rows,
        spec.cols,
        detections,
        intensity_sum,
        z_min,
        z_max,
    )


def _checked_points(points: object) -> np.ndarray:
    if not isinstance(points, np.ndarray):
        raise DataError(
            f'points must be a numpy array (N, 4) float32 [x y z intensity], '
            f'got {type(points).__name__}'
        )
    if points.ndim != 2 or points.shape[1] != 4:
        raise DataError(f'points must have shape (N, 4) [x y z intensity], got {points.shape}')
    if points.dtype != np.float32:
        raise DataError(f'points must be float32, got {points.dtype}')
    finite = np.isfinite(points)
    if not finite.all():
        bad = int(np.count_nonzero(~finite.all(axis=1)))
        raise DataError(
            f'points: {bad} of {points.shape[0]} rows hold NaN or inf (drop them first)'
        )
    return np.ascontiguousarray(points)


def _checked_origin(origin_xy: object) -> tuple[float, float]:
    try:
        ox, oy = (float(v) for v in origin_xy)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ConfigError(
            f'build_grid: origin_xy must be (x, y) in m, got {origin_xy!r}'
        ) from None
    if not (math.isfinite(ox) and math.isfinite(oy)):
        raise ConfigError(f'build_grid: origin_xy must be finite, got {origin_xy!r}')
    return (ox, oy)


class _Accumulators:
    """Per-shape working memory; every array is at its reset value between scans."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.detections = np.zeros(shape, dtype=np.int32)
        self.intensity_sum = np.zeros(shape, dtype=np.float64)
        self.z_min = np.full(shape, np.inf, dtype=np.float32)
        self.z_max = np.full(shape, -np.inf, dtype=np.float32)
        self.rays = np.zeros((*shape, 2), dtype=np.float64)  # observations, path length


_POOL: dict[tuple[int, int], list[_Accumulators]] = {}
_POOL_LOCK = threading.Lock()
_POOL_SHAPES = 4  # grids of more shapes than this drop the oldest's memory


@contextmanager
def _scratch(shape: tuple[int, int]) -> Iterator[_Accumulators]:
    # Each caller takes accumulators out of the pool, so threads never share them; they go
    # back only after a clean pass (which left them reset), never after an exception.
    with _POOL_LOCK:
        free = _POOL.get(shape)
        work = free.pop() if free else None
    if work is None:
        work = _Accumulators(shape)
    yield work
    with _POOL_LOCK:
        if shape not in _POOL and len(_POOL) >= _POOL_SHAPES:
            _POOL.pop(next(iter(_POOL)))
        _POOL.setdefault(shape, []).append(work)


@lru_cache(maxsize=16)
def _count_table(count_max: float) -> np.ndarray:
    # log1p(n) / log1p(count_max) for n = 0 .. ceil(count_max); larger counts read 1.
    n = np.arange(int(math.ceil(count_max)) + 1, dtype=np.float64)
    table = np.minimum(np.log1p(n) / math.log1p(count_max), 1.0).astype(np.float32)
    table.setflags(write=False)
    return table


_LINEAR, _COUNT, _LOG, _DECAY = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True, inline='always')
def _clip01(y):  # pragma: no cover
    # Into [0, 1]; NaN (an empty height) becomes 0.
    if not y > 0.0:
        return 0.0
    return min(y, 1.0)


@numba.njit(cache=True, nogil=True)
def _normalise(src, mode, a, b, table, dst):  # pragma: no cover
    # LINEAR: clip(a v + b); COUNT: table[v]; LOG: clip(b log1p(a v)); DECAY: 1 - exp(-a v).
    # One loop per mode, so that the per-cell work has no branch on the mode (the linear
    # one then runs in SIMD lanes).
    last = table.shape[0] - 1
    rows, cols = src.shape
    if mode == 0:
        for i in range(rows):
            for j in range(cols):
                dst[i, j] = _clip01(a * np.float64(src[i, j]) + b)
    elif mode == 1:
        for i in range(rows):
            for j in range(cols):
                v = np.float64(src[i, j])
                dst[i, j] = _clip01(1.0 if v >= last else table[max(int(v), 0)])
    elif mode == 2:
        for i in range(rows):
            for j in range(cols):
                dst[i, j] = _clip01(b * math.log1p(a * max(np.float64(src[i, j]), 0.0)))
    else:
        for i in range(rows):
            for j in range(cols):
                dst[i, j] = _clip01(1.0 - math.exp(-a * max(np.float64(src[i, j]), 0.0)))


@numba.njit(cache=True, nogil=True)
def _reduce_points(
    points, mask, x_min, y_min, cell, rows, cols, det, isum, zmin, zmax
):  # pragma: no cover
    for k in range(points.shape[0]):
        if not mask[k]:
            continue
        i = math.floor((np.float64(points[k, 0]) - x_min) / cell)
        j = math.floor((np.float64(points[k, 1]) - y_min) / cell)
        if 0 <= i < rows and 0 <= j < cols:
            z = points[k, 2]
            det[i, j] += 1
            isum[i, j] += points[k, 3]
            if z < zmin[i, j]:
                zmin[i, j] = z
            if z > zmax[i, j]:
                zmax[i, j] = z


@numba.njit(cache=True, nogil=True)
def _finalise(
    det,
    isum,
    zmin,
    zmax,
    rays,
    out_intensity,
    out_zmin,
    out_zmax,
    out_det,
    out_obs,
    out_path,
    out_decay,
    observed,
):  # pragma: no cover
    # Accumulators -> layers, and back to their reset values in the same pass.
    for i in range(det.shape[0]):
        for j in range(det.shape[1]):
            n = det[i, j]
            o = rays[i, j, 0]
            length = rays[i, j, 1]
            out_det[i, j] = n
            out_obs[i, j] = o
            out_path[i, j] = length
            observed[i, j] = o > 0
            if n > 0:
                out_intensity[i, j] = isum[i, j] / n
                out_zmin[i, j] = zmin[i, j]
                out_zmax[i, j] = zmax[i, j]
            else:
                out_intensity[i, j] = 0.0
                out_zmin[i, j] = np.nan
                out_zmax[i, j] = np.nan
            if o > 0 and n > 0:
                out_decay[i, j] = n / max(length, MIN_PIECE_M)
            else:
                out_decay[i, j] = 0.0
            det[i, j] = 0
            isum[i, j] = 0.0
            zmin[i, j] = np.inf
            zmax[i, j] = -np.inf
            rays[i, j, 0] = 0.0
            rays[i, j, 1] = 0.0

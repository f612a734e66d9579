"""The Velodyne HDL-64E as mounted on the KITTI car: beams, firing azimuths, self-occlusion.

Geometry measured on real KITTI scans (../shared/reference/kitti-real-stats.md): each beam's
returns lie on a cone ``z = h_k + hypot(x, y) tan(theta_k)``, i.e. a ray of elevation
``theta_k`` starting ``h_k`` above the velodyne origin (about 0.20 m for the upper block of 32
lasers, 0.12 m for the lower). A revolution has about 2154 firing slots per beam: steps of
0.18 degrees with a half step every seventh firing. Points are stored beam by beam, top beam
first, each beam counter-clockwise from straight ahead.

Frame: velodyne (x forward, y left, z up, metres). The sensor can be given a small pitch and
roll with respect to the scene's world frame; rays are cast in the world and the points come
back in the sensor frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from topnet_ros.errors import ConfigError
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

N_BEAMS = 64

# Per-beam elevation (degrees) and ray apex height above the velodyne origin (m), top beam
# first: least-squares cone fits on real KITTI scans.
BEAM_ELEVATION_DEG = (
    1.9367,
    1.574,
    1.3048,
    0.8716,
    0.5788,
    0.1806,
    -0.0888,
    -0.4518,
    -0.8031,
    -1.2012,
    -1.4939,
    -1.8332,
    -2.2076,
    -2.5466,
    -2.8738,
    -3.2359,
    -3.5393,
    -3.9359,
    -4.2155,
    -4.5881,
    -4.9138,
    -5.2508,
    -5.6106,
    -5.9583,
    -6.3289,
    -6.6757,
    -6.999,
    -7.2873,
    -7.6787,
    -8.058,
    -8.3104,
    -8.7114,
    -9.026,
    -9.5735,
    -10.0625,
    -10.4708,
    -10.9569,
    -11.5991,
    -12.1149,
    -12.5621,
    -13.0409,
    -13.4848,
    -14.0482,
    -14.5981,
    -15.1887,
    -15.6568,
    -16.1765,
    -16.5542,
    -17.187,
    -17.7303,
    -18.3232,
    -18.7971,
    -19.3203,
    -19.7363,
    -20.2224,
    -20.7878,
    -21.3177,
    -21.9354,
    -22.4384,
    -22.8562,
    -23.3224,
    -23.9701,
    -24.5065,
    -24.9991,
)
BEAM_APEX_HEIGHT_M = (
    0.2091,
    0.2086,
    0.2083,
    0.2077,
    0.2073,
    0.2068,
    0.2065,
    0.206,
    0.2056,
    0.2051,
    0.2048,
    0.2044,
    0.204,
    0.2036,
    0.2032,
    0.2028,
    0.2025,
    0.2021,
    0.2018,
    0.2014,
    0.2011,
    0.2008,
    0.2005,
    0.2001,
    0.1998,
    0.1995,
    0.1992,
    0.199,
    0.1986,
    0.1984,
    0.1981,
    0.1978,
    0.1258,
    0.1254,
    0.1251,
    0.1247,
    0.1244,
    0.1239,
    0.1236,
    0.1233,
    0.1229,
    0.1226,
    0.1222,
    0.1219,
    0.1215,
    0.1212,
    0.1209,
    0.1207,
    0.1203,
    0.12,
    0.1196,
    0.1194,
    0.1191,
    0.1188,
    0.1186,
    0.1183,
    0.1179,
    0.1176,
    0.1174,
    0.1171,
    0.1169,
    0.1165,
    0.1163,
    0.116,
)

# Self-occlusion by the KITTI car and its roof rack, measured on real scans: for beams 40-63,
# the fraction of firing slots (in tenths) that return anything, per 10-degree azimuth sector
# from -180 degrees. Sectors well below the scene's usual fill are blocked by the vehicle.
_EGO_FIRST_BEAM = 40
_EGO_OCCUPANCY = (
    '899999999999999999999888999999999999',
    '899999999999999999999889999999999988',
    '873999899999999999999888899999999738',
    '845999999999999999999899999999999458',
    '863999999999999999999888999999999638',
    '846998998999999999999889999999999468',
    '874999999997999999999889999999999748',
    '857998899955999999999889899999999578',
    '875998899940799999999889889999999938',
    '858999999902999999999899899999999758',
    '866999999920699999999889889999999948',
    '859999899601999999999888888999999868',
    '037999999900699999999899889999999930',
    '009999899601999999999888888999999600',
    '005999899910499999999888888999999900',
    '007997999800999999999989999999799600',
    '004993999920699999999889889999949800',
    '005956999802999980099989899999569300',
    '002982989920699960049988889999839400',
    '003946889705999940049888899999469100',
    '000991989931996530029688888999819400',
    '001945999819992710015589989999529000',
    '000844999837994510007289988999924100',
    '000315989769990800005388988999401000',
)
# A sector counts as (partly) blocked below this fill; the scene alone keeps these beams,
# which see the ground a few metres away, above it.
_EGO_BLOCK_BELOW = 0.75

SLOTS_PER_REV = 2154


def firing_azimuths_deg(slots: int = SLOTS_PER_REV) -> np.ndarray:
    """Azimuths of one beam's firing slots over a revolution, degrees in [0, 360).

    Steps of two units with every seventh a single unit (0.18 and 0.09 degrees at KITTI's
    rate), scaled so that ``slots`` firings make one revolution.

    Returns:
        (slots,) float64, increasing from 0.
    """
    j = np.arange(slots + 1)
    units = 2 * j - j // 7
    return (units[:-1] * (360.0 / units[-1])).astype(np.float64)


def ego_blocked(beam: np.ndarray, azimuth_deg: np.ndarray) -> np.ndarray:
    """Whether the KITTI car itself blocks a firing (no return), by beam and azimuth.

    Within a partly blocked 10-degree sector the blocked part is the side next to the more
    blocked neighbour, so blocked regions stay contiguous.

    Args:
        beam: (N,) int beam index, 0 = top.
        azimuth_deg: (N,) float azimuth in degrees (any wrap).

    Returns:
        (N,) bool.
    """
    beam = np.asarray(beam)
    az = (np.asarray(azimuth_deg, np.float64) + 180.0) % 360.0
    sector = np.minimum((az // 10.0).astype(np.int64), 35)
    within = (az - sector * 10.0) / 10.0
    table = _ego_table()
    out = np.zeros(beam.shape, bool)
    low = beam >= _EGO_FIRST_BEAM
    if not np.any(low):
        return out
    row = beam[low] - _EGO_FIRST_BEAM
    sec = sector[low]
    frac, from_left = table[0][row, sec], table[1][row, sec]
    w = within[low]
    blocked = np.where(from_left, w < frac, w > 1.0 - frac)
    out[low] = blocked
    return out


_EGO_CACHE: list[tuple[np.ndarray, np.ndarray]] = []


def _ego_table() -> tuple[np.ndarray, np.ndarray]:
    """(blocked fraction, blocked side is the low-azimuth side) per (beam - 40, sector)."""
    if _EGO_CACHE:
        return _EGO_CACHE[0]
    occ = np.array([[int(ch) / 10.0 for ch in row] for row in _EGO_OCCUPANCY])
    # Full fill is about 0.95 (the scene misses a few returns even where nothing blocks).
    frac = np.clip(1.0 - occ / 0.95, 0.0, 1.0)
    frac[occ >= _EGO_BLOCK_BELOW] = 0.0
    left = np.roll(occ, 1, axis=1)
    right = np.roll(occ, -1, axis=1)
    from_left = left <= right
    _EGO_CACHE.append((frac, from_left))
    return _EGO_CACHE[0]


@dataclass(frozen=True)
class SensorPose:
    """Mounting of the sensor for one scan: height above ground and small tilts.

    Attributes:
        height_m: velodyne origin above the ground under the car, m.
        pitch_rad: rotation about y (positive tilts the beams down ahead), rad.
        roll_rad: rotation about x, rad.
    """

    height_m: float = KITTI_SENSOR_HEIGHT_M
    pitch_rad: float = 0.0
    roll_rad: float = 0.0

    def rotation(self) -> np.ndarray:
        """(3, 3) rotation from the sensor frame to the world frame."""
        cp, sp = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        cr, sr = math.cos(self.roll_rad), math.sin(self.roll_rad)
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        return ry @ rx


@dataclass(frozen=True)
class Hdl64:
    """The beam geometry and range behaviour of the HDL-64E in KITTI.

    Attributes:
        elevation_deg: (64,) beam elevations, top first, degrees.
        apex_height_m: (64,) ray start heights above the velodyne origin, m.
        slots_per_rev: firing slots per beam per revolution.
        max_range_m: KITTI drops returns farther than this from the origin.
        min_range_m: returns closer than this are dropped.
        range_noise_m: standard deviation of the range error, m.
        azimuth_offset_deg: (64,) per-beam azimuth offsets of the firing pattern, degrees.
        elevation_jitter_deg: per-beam elevation error drawn per sensor, degrees (std).
        azimuth_jitter_deg: per-firing azimuth error, degrees (std).
    """

    elevation_deg: tuple[float, ...] = BEAM_ELEVATION_DEG
    apex_height_m: tuple[float, ...] = BEAM_APEX_HEIGHT_M
    slots_per_rev: int = SLOTS_PER_REV
    max_range_m: float = 80.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.012
    azimuth_offset_deg: tuple[float, ...] = tuple(((k * 37) % 64) * 0.09 / 64 for k in range(64))
    elevation_jitter_deg: float = 0.0
    azimuth_jitter_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ('elevation_deg', 'apex_height_m', 'azimuth_offset_deg'):
            if len(getattr(self, name)) != N_BEAMS:
                raise ConfigError(f'Hdl64: {name} needs {N_BEAMS} values')
        if self.slots_per_rev < 64:
            raise ConfigError(f'Hdl64: slots_per_rev must be >= 64, got {self.slots_per_rev}')
        if not 0 < self.min_range_m < self.max_range_m:
            raise ConfigError('Hdl64: need 0 < min_range_m < max_range_m')

    def rays(self, rng: np.random.Generator | None = None, pose: SensorPose | None = None) -> Rays:
        """The firings of one revolution that the ego car does not block, in storage order.

        Args:
            rng: draws the elevation and azimuth jitter (None: no jitter).
            pose: the sensor's mounting; None is the nominal KITTI mounting.

        Returns:
            The rays, top beam first, each beam counter-clockwise from straight ahead.
        """
        pose = SensorPose() if pose is None else pose
        jitter = rng is not None and (self.elevation_jitter_deg > 0 or self.azimuth_jitter_deg > 0)
        if jitter:
            beam, slot, origins_s, dirs_s = self._sensor_rays(rng)
        else:
            key = (self, 'nominal')
            if key not in _RAY_CACHE:
                _RAY_CACHE.clear()  # one sensor at a time is the common case
                _RAY_CACHE[key] = self._sensor_rays(None)
            beam, slot, origins_s, dirs_s = _RAY_CACHE[key]
        rot = pose.rotation()
        return Rays(
            beam=beam,
            slot=slot,
            origins_sensor=origins_s,
            dirs_sensor=dirs_s,
            origins_world=rotate(origins_s, rot),
            dirs_world=rotate(dirs_s, rot),
            ray_ids=beam.astype(np.int64) * self.slots_per_rev + slot,
            n_slots=N_BEAMS * self.slots_per_rev,
        )

    def _sensor_rays(
        self, rng: np.random.Generator | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(beam, slot, origins, dirs) of the unblocked firings, sensor frame."""
        slots = self.slots_per_rev
        base = firing_azimuths_deg(slots)
        elev = np.asarray(self.elevation_deg, np.float64)
        az_off = np.asarray(self.azimuth_offset_deg, np.float64)
        if rng is not None and self.elevation_jitter_deg > 0:
            elev = elev + rng.normal(0.0, self.elevation_jitter_deg, N_BEAMS)
        az = base[None, :] + az_off[:, None]  # (64, slots)
        if rng is not None and self.azimuth_jitter_deg > 0:
            az = az + rng.normal(0.0, self.azimuth_jitter_deg, az.shape)
        # Wrap to (-180, 180] as atan2 reports it, keeping the storage order.
        az = np.where(az > 180.0, az - 360.0, az).reshape(-1)
        beam = np.repeat(np.arange(N_BEAMS, dtype=np.int32), slots)
        keep = ~ego_blocked(beam, az)
        beam = beam[keep]
        slot = np.tile(np.arange(slots, dtype=np.int32), N_BEAMS)[keep]
        azr = np.radians(az[keep])
        el = np.radians(elev)
        cos_el = np.cos(el)[beam]
        dirs = np.empty((len(beam), 3), np.float64)
        dirs[:, 0] = cos_el * np.cos(azr)
        dirs[:, 1] = cos_el * np.sin(azr)
        dirs[:, 2] = np.sin(el)[beam]
        origins = np.zeros_like(dirs)
        origins[:, 2] = np.asarray(self.apex_height_m, np.float64)[beam]
        for arr in (beam, slot, dirs, origins):
            arr.setflags(write=False)
        return beam, slot, origins, dirs


_RAY_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def rotate(points: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``points @ rot.T`` for (N, 3) float64 without BLAS (threads cost more than they give)."""
    if np.array_equal(rot, np.eye(3)):
        return points
    out = np.empty_like(points)
    for i in range(3):
        out[:, i] = points[:, 0] * rot[i, 0] + points[:, 1] * rot[i, 1] + points[:, 2] * rot[i, 2]
    return out


@dataclass(frozen=True)
class Rays:
    """One revolution's rays.

    Attributes:
        beam: (N,) int32 beam index, 0 = top.
        slot: (N,) int32 firing slot within the beam.
        origins_sensor, dirs_sensor: (N, 3) float64 ray start and unit direction, sensor frame.
        origins_world, dirs_world: (N, 3) float64 the same in the world frame.
        ray_ids: (N,) int64 beam * slots + slot.
        n_slots: firings in a revolution, blocked ones included.
    """

    beam: np.ndarray
    slot: np.ndarray
    origins_sensor: np.ndarray
    dirs_sensor: np.ndarray
    origins_world: np.ndarray
    dirs_world: np.ndarray
    ray_ids: np.ndarray
    n_slots: int

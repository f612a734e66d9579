"""Synthetic KITTI: LiDAR scans of random street scenes, written in KITTI's object layout.

``topnet simulate OUT --frames N --seed S`` writes OUT/training/{velodyne, label_2, calib}
and OUT/ImageSets/{train, val}.txt, so every KITTI tool (train, eval, kitti2bag, replay,
render) runs on it. A frame depends only on (seed, frame index): the same command gives the
same bytes, with one process or many (``--jobs``).

Each frame's files are written under temporary names and renamed into place, the velodyne
scan last: a frame is listed (frames are the scans in velodyne/) only once its label and
calib are whole, so an interrupted run leaves only whole frames. ``--resume`` skips frames
already there.

The scene, sensor and labelling live in :mod:`topnet_ros.data.sim`; this module puts a frame
together (:func:`simulate_frame`) and writes data sets (:func:`simulate_dataset`). Each frame
also draws its sensor response and mounting within real ranges (:class:`Randomisation`,
:class:`PoseJitter`); bench/realism.py measures the scans against real HDL-64E figures.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from topnet_ros.data import kitti
from topnet_ros.data.sim import materials as mt
from topnet_ros.data.sim import raycast as rc
from topnet_ros.data.sim.labels import (
    FrameLabels,
    LabelRules,
    label_scene,
    quantise_box,
    sensor_to_world_box,
    world_to_sensor_box,
)
from topnet_ros.data.sim.scene import Scene, SceneConfig, generate_scene
from topnet_ros.data.sim.sensor import Hdl64, SensorPose
from topnet_ros.errors import ConfigError, DataError, writing
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

# Farthest distance a ray is followed (returns beyond the sensor's max range are dropped).
_T_MAX_M = 100.0
# Rays start within this horizontal distance of the velodyne's z axis (camera 2 included).
_ORIGIN_PAD_M = 0.5


@dataclass(frozen=True)
class PoseJitter:
    """Per-scan spread of the sensor mounting (the car pitches and rolls on its springs).

    Attributes:
        height_m: mean sensor height above the ground, m (KITTI: KITTI_SENSOR_HEIGHT_M).
        height_std_m: its standard deviation, m.
        pitch_std_rad, roll_std_rad: tilt of the sensor against the world, rad (0.15 deg).
    """

    height_m: float = KITTI_SENSOR_HEIGHT_M
    height_std_m: float = 0.02
    pitch_std_rad: float = 0.0026
    roll_std_rad: float = 0.0026

    def draw(self, rng: np.random.Generator) -> SensorPose:
        """One scan's pose."""
        return SensorPose(
            height_m=self.height_m + rng.normal(0.0, self.height_std_m),
            pitch_rad=rng.normal(0.0, self.pitch_std_rad),
            roll_rad=rng.normal(0.0, self.roll_std_rad),
        )


@dataclass(frozen=True)
class Randomisation:
    """Per-frame draws of the sensor response within the real ranges (domain randomisation),
    so that a model learns what real scans share rather than one simulated sensor.

    Each (low, high) pair multiplies or replaces the base figure of every frame, drawn
    uniformly; jitters are standard deviations. The scene's own spreads (sizes, materials,
    slopes, clutter, layout) live in SceneConfig, the mounting's in PoseJitter.

    Attributes:
        reflectance_gain: factor on every reflectance.
        dropout_scale: factor on every material's no-return chances.
        zero_scale: factor on every material's chance of a return reading 0.
        fade_start_m: range where reflectance starts to fade, m.
        fade_length_m: length of that fade, m.
        far_dropout_m: length scale of the far, grazing dropout, m.
        elevation_jitter_deg: per-beam elevation error of a frame's sensor, degrees.
        azimuth_jitter_deg: per-firing azimuth error, degrees.
    """

    reflectance_gain: tuple[float, float] = (0.92, 1.08)
    dropout_scale: tuple[float, float] = (0.8, 1.2)
    zero_scale: tuple[float, float] = (0.8, 1.25)
    fade_start_m: tuple[float, float] = (17.0, 23.0)
    fade_length_m: tuple[float, float] = (18.0, 26.0)
    far_dropout_m: tuple[float, float] = (50.0, 70.0)
    elevation_jitter_deg: float = 0.02
    azimuth_jitter_deg: float = 0.005

    def returns(self, rng: np.random.Generator, base: mt.ReturnModel) -> mt.ReturnModel:
        """The frame's return model."""
        return replace(
            base,
            reflectance_gain=base.reflectance_gain * rng.uniform(*self.reflectance_gain),
            dropout_scale=base.dropout_scale * rng.uniform(*self.dropout_scale),
            zero_scale=base.zero_scale * rng.uniform(*self.zero_scale),
            fade_start_m=rng.uniform(*self.fade_start_m),
            fade_length_m=rng.uniform(*self.fade_length_m),
            far_dropout_m=rng.uniform(*self.far_dropout_m),
        )

    def sensor(self, base: Hdl64) -> Hdl64:
        """The frame's sensor (its jitters drawn when its rays are made)."""
        return replace(
            base,
            elevation_jitter_deg=self.elevation_jitter_deg,
            azimuth_jitter_deg=self.azimuth_jitter_deg,
        )


@dataclass(frozen=True)
class SimConfig:
    """Everything that shapes a simulated frame.

    ``randomise`` None simulates every frame with the base sensor and return model exactly
    (tests of geometry use that); the default draws them per frame.
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    sensor: Hdl64 = field(default_factory=Hdl64)
    returns: mt.ReturnModel = field(default_factory=mt.ReturnModel)
    pose: PoseJitter = field(default_factory=PoseJitter)
    labels: LabelRules = field(default_factory=LabelRules)
    randomise: Randomisation | None = field(default_factory=Randomisation)


@dataclass(frozen=True)
class SimFrame:
    """One simulated frame.

    Attributes:
        points: (N, 4) float32 [x y z reflectance], sensor (velodyne) frame, KITTI's order
            and rounding (1 mm, 0.01).
        point_object: (N,) int32 scene object index each point hit, -1 for background.
        point_code: (N,) int32 ray-cast hit code (primitive index, or raycast.HIT_* codes).
        beam: (N,) int32 beam of each point (0 = top).
        n_rays: firings of the revolution (blocked by the ego car included).
        labels: the label_2 objects and their origins.
        calib: the frame's calibration.
        scene: the scene, world frame.
        pose: the sensor's mounting for this scan.
        timings_ms: wall time of each stage (scene, rays, cast, returns, labels), ms.
    """

    points: np.ndarray
    point_object: np.ndarray
    point_code: np.ndarray
    beam: np.ndarray
    n_rays: int
    labels: FrameLabels
    calib: kitti.Calibration
    scene: Scene
    pose: SensorPose
    timings_ms: dict[str, float] = field(default_factory=dict)


def frame_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of frame ``index`` of a data set with ``seed``."""
    if seed < 0 or index < 0:
        raise ConfigError(f'seed and frame index must be >= 0, got {seed}, {index}')
    return np.random.SeedSequence([int(seed), int(index)])


def hit_materials(
    scene: Scene, code: np.ndarray, points_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Material id and albedo of each hit (primitives, ground bands, lane marks, kerbs).

    Args:
        scene: the scene.
        code: (N,) int32 hit codes of returns (no HIT_NONE).
        points_world: (N, 3) hit points, world frame.

    Returns:
        material (N,) int64, albedo (N,) float64.
    """
    a = scene.arrays
    mat = np.empty(len(code), np.int64)
    alb = np.empty(len(code), np.float64)
    prim = code >= 0
    mat[prim] = a.prim_mat[code[prim]]
    alb[prim] = a.prim_albedo[code[prim]]
    kerb = code <= rc.HIT_KERB_BASE
    mat[kerb] = mt.CONCRETE
    alb[kerb] = scene.kerb_albedo
    ground = ~prim & ~kerb
    band = rc.HIT_GROUND_BASE - code[ground]
    mat[ground] = scene.band_material[band]
    alb[ground] = scene.band_albedo[band]
    if len(scene.markings) and ground.any():
        u, lat = scene.road.to_road(points_world[ground, 0], points_world[ground, 1])
        d = np.abs(lat[:, None] - scene.markings[None, :, 0])
        on = d <= scene.markings[None, :, 1]
        dashed = scene.markings[None, :, 2] > 0
        # Dashes 3 m long every 9 m (German urban lane lines).
        on &= ~dashed | (np.mod(u, 9.0)[:, None] < 3.0)
        mark = on.any(axis=1) & np.isin(band, (2, 3))  # the two road halves
        idx = np.flatnonzero(ground)[mark]
        mat[idx] = mt.MARKING
        alb[idx] = 0.6
    return mat, alb


def simulate_frame(seed: int, index: int, config: SimConfig | None = None) -> SimFrame:
    """Simulate frame ``index`` of the data set with ``seed`` (deterministic).

    Returns:
        The frame: scan, labels, calibration and the scene behind them.
    """
    config = SimConfig() if config is None else config
    ss = frame_seed_sequence(seed, index)
    rng_pose, rng_scene, rng_sensor, rng_returns, rng_random = (
        np.random.default_rng(s) for s in ss.spawn(5)
    )
    sensor = config.sensor
    returns = config.returns
    if config.randomise is not None:
        sensor = config.randomise.sensor(sensor)
        returns = config.randomise.returns(rng_random, returns)
    hash_seed = int(ss.generate_state(1)[0] & 0x7FFFFFFF)
    calib = kitti.default_calibration()
    pose = config.pose.draw(rng_pose)
    rot = pose.rotation()

    def quantise(world_box: np.ndarray) -> np.ndarray:
        sensor_box = quantise_box(world_to_sensor_box(world_box, rot), calib)
        return sensor_to_world_box(sensor_box, rot)

    clock = [time.perf_counter()]
    timings: dict[str, float] = {}

    def lap(name: str) -> None:
        now = time.perf_counter()
        timings[name] = (now - clock[0]) * 1e3
        clock[0] = now

    scene = generate_scene(rng_scene, config.scene, pose.height_m, quantise)
    a = scene.arrays
    bins = rc.build_azimuth_bins(a.prim_par, _ORIGIN_PAD_M, rc.N_AZIMUTH_BINS)
    lap('scene')
    rays = sensor.rays(rng_sensor, pose)
    lap('rays')
    t, code, cos_inc = rc.cast_rays(
        rays.origins_world,
        rays.dirs_world,
        _T_MAX_M,
        rays.ray_ids,
        a.prim_type,
        a.prim_par,
        a.prim_obj,
        a.plane_start,
        a.plane_count,
        a.planes,
        bins[0],
        bins[1],
        scene.ground,
        scene.band_edges,
        scene.band_offsets,
        scene.band_slopes,
        hash_seed,
    )
    lap('cast')
    hit = np.isfinite(t)
    t_noisy = t[hit] + rng_returns.normal(0.0, sensor.range_noise_m, int(hit.sum()))
    pts = rays.origins_sensor[hit] + t_noisy[:, None] * rays.dirs_sensor[hit]
    rng_m = np.linalg.norm(pts, axis=1)
    code_h = code[hit]
    pts_world = rays.origins_world[hit] + t[hit][:, None] * rays.dirs_world[hit]
    mat, alb = hit_materials(scene, code_h, pts_world)
    patchy = np.isin(mat, mt.TEXTURED)
    alb[patchy] *= mt.texture(pts_world[patchy, :2], hash_seed)
    refl, keep = returns.apply(rng_returns, mat, alb, cos_inc[hit], rng_m)
    keep &= (rng_m >= sensor.min_range_m) & (rng_m <= sensor.max_range_m)
    points = np.empty((int(keep.sum()), 4), np.float32)
    points[:, :3] = np.round(pts[keep], 3)
    points[:, 3] = refl[keep]
    code_k = code_h[keep]
    point_object = np.where(code_k >= 0, a.prim_obj[np.maximum(code_k, 0)], -1).astype(np.int32)
    lap('returns')
    labels = label_scene(scene, rot, calib, bins, hash_seed, config.labels)
    lap('labels')
    return SimFrame(
        points=points,
        point_object=point_object,
        point_code=code_k,
        beam=rays.beam[hit][keep],
        n_rays=rays.n_slots,
        labels=labels,
        calib=calib,
        scene=scene,
        pose=pose,
        timings_ms=timings,
    )


# ---------------------------------------------------------------------------------------------
# Writing data sets


def frame_id(index: int) -> str:
    """KITTI's six-digit frame name."""
    return f'{index:06d}'


def _replace_atomically(write: Callable[[Path], None], path: Path) -> None:
    """Write via ``write(tmp_path)`` then rename over ``path`` (same folder, so atomic)."""
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        write(tmp)
        with writing(path, 'the data set'):
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_frame(split_dir: Path, index: int, frame: SimFrame) -> None:
    """Write one frame's calib, label and scan; the scan last, so it marks a whole frame."""
    name = frame_id(index)
    for sub in ('calib', 'label_2', 'velodyne'):
        with writing(split_dir / sub, 'the data set'):
            (split_dir / sub).mkdir(parents=True, exist_ok=True)
    _replace_atomically(
        lambda p: kitti.write_calib(p, frame.calib), split_dir / 'calib' / f'{name}.txt'
    )
    _replace_atomically(
        lambda p: kitti.write_label(p, frame.labels.objects), split_dir / 'label_2' / f'{name}.txt'
    )
    _replace_atomically(
        lambda p: kitti.write_velodyne(p, frame.points), split_dir / 'velodyne' / f'{name}.bin'
    )


def _frame_done(split_dir: Path, index: int) -> bool:
    name = frame_id(index)
    return all(
        (split_dir / sub / f'{name}{ext}').is_file()
        for sub, ext in (('velodyne', '.bin'), ('label_2', '.txt'), ('calib', '.txt'))
    )


def _work(job: tuple[str, int, int, SimConfig]) -> int:
    """Simulate and write one frame (a worker process's unit of work)."""
    split_dir, seed, index, config = job
    write_frame(Path(split_dir), index, simulate_frame(seed, index, config))
    return index


def split_frames(
    indices: list[int] | np.ndarray, seed: int, val_fraction: float
) -> tuple[list[str], list[str]]:
    """Train / val frame ids of frame ``indices``: each frame's side is fixed by (seed, index),
    so a data set grown with ``--start`` keeps every earlier frame where it was.

    Returns:
        (train ids, val ids), each sorted.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise ConfigError(f'val_fraction must be in [0, 1], got {val_fraction}')
    idx = np.sort(np.asarray(indices, np.int64).reshape(-1))
    h = (idx * 0x9E3779B1 + (int(seed) & 0xFFFFFFFF) * 0x632BE5AB + 0x5E1) & 0xFFFFFFFF
    h = (((h >> 16) ^ h) * 0x45D9F3B) & 0xFFFFFFFF
    h = (((h >> 16) ^ h) * 0x45D9F3B) & 0xFFFFFFFF
    is_val = (((h >> 16) ^ h) / 4294967296.0) < val_fraction
    return [frame_id(i) for i in idx[~is_val]], [frame_id(i) for i in idx[is_val]]


def _whole_frames(split_dir: Path) -> list[int]:
    """Indices of the frames in a split folder whose scan, label and calib are all there."""
    scans = split_dir / 'velodyne'
    if not scans.is_dir():
        return []
    out = []
    for path in scans.glob('*.bin'):
        if path.stem.isdigit() and _frame_done(split_dir, int(path.stem)):
            out.append(int(path.stem))
    return sorted(out)


def simulate_dataset(
    out: str | Path,
    n_frames: int,
    seed: int = 0,
    *,
    jobs: int = 1,
    start: int = 0,
    val_fraction: float = 0.2,
    resume: bool = False,
    config: SimConfig | None = None,
    on_frames: Callable[[int], None] | None = None,
) -> Path:
    """Write a synthetic KITTI object data set.

    Args:
        out: root folder; gets training/{velodyne,label_2,calib} and ImageSets/{train,val}.txt.
        n_frames: number of frames.
        seed: data set seed; frame i depends only on (seed, i).
        jobs: worker processes (1: in this process).
        start: index of the first frame (to grow a data set).
        val_fraction: share of frames listed in val.txt (each frame's side is fixed by the
            seed and its index; ImageSets list every whole frame in the folder).
        resume: skip frames whose files are all there.
        config: simulator settings.
        on_frames: called with each number of frames done (those skipped by ``resume``
            first), e.g. to draw a progress bar.

    Returns:
        The split folder (OUT/training).
    """
    if n_frames < 1:
        raise ConfigError(f'--frames must be >= 1, got {n_frames}')
    if jobs < 1:
        raise ConfigError(f'--jobs must be >= 1, got {jobs}')
    config = SimConfig() if config is None else config
    root = Path(out)
    split_dir = root / 'training'
    try:
        split_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DataError(f'{split_dir}: cannot create the output folder: {err}') from None
    todo = [
        i for i in range(start, start + n_frames) if not (resume and _frame_done(split_dir, i))
    ]
    report = on_frames or (lambda n: None)
    report(n_frames - len(todo))
    for _ in _run_jobs([(str(split_dir), seed, i, config) for i in todo], jobs):
        report(1)
    # Every whole frame in the folder, so a data set grown with --start lists all of them.
    train, val = split_frames(_whole_frames(split_dir), seed, val_fraction)
    sets = root / 'ImageSets'
    with writing(sets, 'the image sets'):
        sets.mkdir(parents=True, exist_ok=True)
    for name, ids in (('train', train), ('val', val)):
        text = ''.join(f'{i}\n' for i in ids)

        def write(p: Path, text: str = text) -> None:
            with writing(p, 'the image set'):
                p.write_text(text)

        _replace_atomically(write, sets / f'{name}.txt')
    return split_dir


def _run_jobs(work: list[tuple[str, int, int, SimConfig]], jobs: int) -> Iterator[int]:
    if jobs == 1 or len(work) <= 1:
        for job in work:
            yield _work(job)
        return
    import multiprocessing

    # Spawned workers: no forked numba or thread state; each loads the cached kernels.
    ctx = multiprocessing.get_context('spawn')
    with ctx.Pool(min(jobs, len(work))) as pool:
        yield from pool.imap_unordered(_work, work, chunksize=1)

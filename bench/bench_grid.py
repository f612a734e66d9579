"""Gridding time per scan (one thread): every feature set at 0.10 and 0.15 m.

Scans: one simulated KITTI-like scan (topnet_ros.data.simulate; about 115k points) and the
real frames in ../shared/kitti-samples (113k-120k points). Field of view: 'camera' (KITTI
frames: projection into image_2 with the frame's calibration, about 19k points kept),
'angle' (the default horizontal crop, -40..41 degrees, for live clouds) and 'off' (every
point casts a ray; the grid is still the paper's 60 m x 60 m in front of the sensor).
build_grid includes the FoV crop, ground fit (F1*), ray casting and all seven layers into
fresh arrays; 'F1 out=' reuses the previous grid's arrays (a stream of scans); to_tensor is
timed on its own. Each case prints the best thread CPU time (the cost of the code, also on
a machine shared with other jobs) and the best and median wall times of --repeats runs.

    python bench/bench_grid.py [--repeats 15] [--quick]

Targets (issue 4): F1 with the camera crop under 25 ms at 0.10 m, under 15 ms at 0.15 m.
"""

from __future__ import annotations

import os

os.environ.setdefault('NUMBA_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from topnet_ros.config import FEATURE_SETS, GridSpec
from topnet_ros.grid import AngleFov, FovCrop, ImageFov, build_grid
from topnet_ros.grid import features as grid_features
from topnet_ros.grid.raycast import cast_rays

SAMPLES = Path(__file__).resolve().parent.parent.parent / 'shared' / 'kitti-samples'
TARGETS_MS = {0.10: 25.0, 0.15: 15.0}


def load_scans(quick: bool) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """(name, points (N, 4) float32, velo -> image_2 matrix (3, 4) or None)."""
    scans = []
    try:
        from topnet_ros.data.simulate import simulate_frame

        frame = simulate_frame(seed=0, index=0)
        scans.append(('simulated', frame.points, frame.calib.velo_to_image_matrix()))
    except ImportError as err:  # the simulator is optional for this bench
        print(f'(no simulated scan: {err})')
    velodyne = SAMPLES / 'training' / 'velodyne'
    if velodyne.is_dir():
        from topnet_ros.data.kitti import read_calib, read_velodyne

        for path in sorted(velodyne.glob('*.bin'))[: 1 if quick else None]:
            calib = read_calib(SAMPLES / 'training' / 'calib' / f'{path.stem}.txt')
            scans.append((f'kitti {path.stem}', read_velodyne(path), calib.velo_to_image_matrix()))
    else:
        print(f'(no KITTI samples at {SAMPLES})')
    return scans


@dataclass
class Timing:
    """Per-call times in ms: thread CPU time (best) and wall time (best, median)."""

    cpu: float
    wall: float
    wall_median: float

    def __str__(self) -> str:
        return f'{self.cpu:6.2f} {self.wall:6.2f} {self.wall_median:6.2f}'


def timed(fn: Callable[[], object], repeats: int) -> Timing:
    """Times of ``fn`` over ``repeats`` calls, after one warm-up call.

    Thread CPU time does not count the time the thread waits for a core, so it stays the
    cost of the code on a machine shared with other jobs; wall time shows the neighbours.
    """
    fn()
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.thread_time(), time.perf_counter()
        fn()
        wall.append((time.perf_counter() - w0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return Timing(min(cpu), min(wall), statistics.median(wall))


def stage_times(points: np.ndarray, fov: FovCrop | None, spec: GridSpec, repeats: int) -> str:
    """Best times of the F1 stages: crop, ray casting, point reduction, finalisation."""
    mask = np.ones(len(points), dtype=bool) if fov is None else fov.mask(points)
    work = grid_features._Accumulators(spec.shape)
    layers = [np.empty(spec.shape, dtype=np.float32) for _ in range(7)]
    observed = np.empty(spec.shape, dtype=bool)

    def finalise() -> None:
        grid_features._finalise(
            work.detections,
            work.intensity_sum,
            work.z_min,
            work.z_max,
            work.rays,
            *layers,
            observed,
        )

    # The accumulators just grow across the timed runs (same cost); finalise resets them.
    crop = timed(lambda: None if fov is None else fov.mask(points), repeats).cpu
    rays = timed(lambda: cast_rays(points, mask, spec, work.rays), repeats).cpu
    reduce = timed(
        lambda: grid_features.reduce_points(
            points, mask, spec, work.detections, work.intensity_sum, work.z_min, work.z_max
        ),
        repeats,
    ).cpu
    final = timed(finalise, repeats).cpu
    return f'crop {crop:5.2f}  rays {rays:6.2f}  points {reduce:5.2f}  finalise {final:5.2f}'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--repeats', type=int, default=15, help='timed runs per case')
    parser.add_argument('--quick', action='store_true', help='one KITTI frame, 5 repeats')
    args = parser.parse_args()
    repeats = 5 if args.quick else args.repeats
    scans = load_scans(args.quick)
    if not scans:
        print('no scans to time')
        return 1
    print(
        f'numba threads {os.environ.get("NUMBA_NUM_THREADS")}, {repeats} repeats; ms per '
        'scan as "cpu wall wall-median": best thread CPU time, best and median wall '
        'time'
    )
    failures = []
    for name, points, velo_to_image in scans:
        fovs: dict[str, FovCrop | None] = {'angle': AngleFov(), 'off': None}
        if velo_to_image is not None:
            fovs = {'camera': ImageFov(velo_to_image), **fovs}
        print(f'\n== {name}: {len(points)} points')
        print(
            f'  {"crop":6s} {"rays":>6s} {"cell":>6s}  '
            + ''.join(f'{fs:>21s}' for fs in (*FEATURE_SETS, 'F1 out=', 'to_tensor F1'))
        )
        for fov_name, fov in fovs.items():
            kept = len(points) if fov is None else int(fov.mask(points).sum())
            for cell in (0.10, 0.15):
                spec = GridSpec.preset(cell)
                row = []
                for fs in FEATURE_SETS:
                    timing = timed(partial(build_grid, points, spec, fs, fov=fov), repeats)
                    row.append(timing)
                    if fov_name == 'camera' and fs == 'F1' and timing.cpu > TARGETS_MS[cell]:
                        failures.append(f'{name} {cell} m: {timing.cpu:.2f} ms')
                grid = build_grid(points, spec, 'F1', fov=fov)
                row.append(
                    timed(partial(build_grid, points, spec, 'F1', fov=fov, out=grid), repeats)
                )
                row.append(timed(grid.to_tensor, repeats))
                print(
                    f'  {fov_name:6s} {kept:6d} {cell:4.2f} m  '
                    + ''.join(f'{str(t):>21s}' for t in row)
                )
                print(f'  {"":22s}F1 stages (cpu): ' + stage_times(points, fov, spec, repeats))
    print()
    for cell, target in TARGETS_MS.items():
        print(f'target: F1, camera crop, {cell:.2f} m < {target:.0f} ms (thread CPU time)')
    if failures:
        print('over target:', '; '.join(failures))
    else:
        print('all camera-crop F1 cases within target')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

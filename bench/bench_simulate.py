"""Speed of the LiDAR scene simulator: seconds per frame on one core, by stage.

    .venv/bin/python bench/bench_simulate.py [--frames 20] [--seed 0] [--write DIR --jobs N]

Prints wall and CPU time per frame (median and mean over the frames, after one warm-up frame
that loads the compiled kernels), the share of each stage (scene, rays, cast, returns,
labels) and the rays and points per scan. With --write it also times writing a data set
through ``simulate_dataset`` with --jobs processes.
"""

from __future__ import annotations

import os

# One thread, before numpy loads: BLAS threads only slow the small products down.
os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('NUMBA_NUM_THREADS', '1')

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from topnet_ros.data.simulate import simulate_dataset, simulate_frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=20)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--write', type=Path, default=None, help='also time writing here')
    parser.add_argument('--jobs', type=int, default=1)
    args = parser.parse_args()

    t0 = time.perf_counter()
    simulate_frame(args.seed, 10_000)
    print(f'warm-up frame (kernel load or compile): {time.perf_counter() - t0:.2f} s')
    wall, cpu, stages, points, rays, prims = [], [], [], [], [], []
    for i in range(args.frames):
        w, c = time.perf_counter(), time.process_time()
        frame = simulate_frame(args.seed, i)
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
        stages.append(frame.timings_ms)
        points.append(len(frame.points))
        rays.append(frame.n_rays)
        prims.append(len(frame.scene.arrays.prim_type))
    print(
        f'frames: {args.frames}, rays per scan: {rays[0]}, points per scan: median '
        f'{np.median(points):.0f}, primitives per scene: median {np.median(prims):.0f}'
    )
    print(
        f's/frame wall: median {np.median(wall):.3f}, mean {np.mean(wall):.3f}, '
        f'max {np.max(wall):.3f}'
    )
    print(
        f's/frame CPU:  median {np.median(cpu):.3f}, mean {np.mean(cpu):.3f}, '
        f'min {np.min(cpu):.3f}'
    )
    total = sum(np.median([s[k] for s in stages]) for k in stages[0])
    for key in stages[0]:
        med = np.median([s[key] for s in stages])
        print(f'  {key:8s} {med:7.1f} ms  ({100 * med / total:4.1f} %)')
    if args.write is not None:
        out = args.write / 'bench_simulate'
        shutil.rmtree(out, ignore_errors=True)
        w = time.perf_counter()
        simulate_dataset(out, args.frames, args.seed, jobs=args.jobs)
        elapsed = time.perf_counter() - w
        print(
            f'simulate_dataset --jobs {args.jobs}: {args.frames} frames in {elapsed:.2f} s, '
            f'{elapsed / args.frames:.3f} s/frame (with writing and start-up)'
        )
        shutil.rmtree(out, ignore_errors=True)


if __name__ == '__main__':
    main()

"""Detector inference time per scan, per preset at its resolution, on one CPU thread.

Each preset's whole Pipeline runs on real KITTI scans (../shared/kitti-samples; a synthetic
scan where they are absent) with the pipeline's default field of view (the camera's angle,
as the node uses): gridding, tensor, network (backbone, RPN, proposals, second stage),
postprocess (decode, thresholds, NMS) and heights. Weights are random unless --model gives
a trained file for `default`; random weights give few detections above a 0.3 threshold, so
`default` is also timed at threshold 0 (every proposal decoded and through rotated NMS, the
worst case). Times: best and median of --repeats runs after one warm-up, milliseconds (the
ResNet presets: --paper-repeats runs of the first scan on a CPU).

    python bench/bench_detector.py [--presets default,net1] [--precision fp32,bf16]
                                   [--repeats 5] [--model FILE] [--device cpu|cuda]

Target (issue 8): `default` under 100 ms per scan in total on one thread (bf16 allowed).
The ResNet-101 presets take seconds per scan on one CPU thread (their second stage runs
ResNet conv5 on 300 crops); they are meant for a GPU.
"""

from __future__ import annotations

import os

os.environ.setdefault('NUMBA_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from benchlib import random_scan

from topnet_ros.config import MODEL_PRESETS
from topnet_ros.detector.checkpoint import load_model
from topnet_ros.detector.model import TopNetDetector
from topnet_ros.errors import ConfigError
from topnet_ros.pipeline import Pipeline

SAMPLES = Path(__file__).resolve().parent.parent.parent / 'shared' / 'kitti-samples'
STAGES = ('grid', 'tensor', 'network', 'postprocess', 'heights')


def load_scans() -> list[tuple[str, np.ndarray]]:
    """(name, points (N, 4) float32) of the KITTI samples, or one synthetic scan."""
    velodyne = SAMPLES / 'training' / 'velodyne'
    if velodyne.is_dir():
        return [
            (p.stem, np.fromfile(p, dtype=np.float32).reshape(-1, 4))
            for p in sorted(velodyne.glob('*.bin'))
        ]
    print(f'(no KITTI samples at {SAMPLES}: one synthetic scan)')
    return [('synthetic', random_scan())]


def time_pipeline(
    pipe: Pipeline, scans: list[tuple[str, np.ndarray]], repeats: int
) -> tuple[float, float, dict[str, float], float]:
    """(best total, median total, median per stage, mean detections) over scans x repeats."""
    totals, stages, counts = [], {s: [] for s in STAGES}, []
    for _, points in scans:
        pipe(points)  # warm-up (numba, oneDNN kernels, caches)
        for _ in range(repeats):
            result = pipe(points)
            totals.append(result.timings_ms['total'])
            for s in STAGES:
                stages[s].append(result.timings_ms[s])
            counts.append(len(result.detections))
    medians = {s: statistics.median(v) for s, v in stages.items()}
    return min(totals), statistics.median(totals), medians, float(np.mean(counts))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--presets', default=','.join(MODEL_PRESETS), help='comma-separated')
    parser.add_argument('--precision', default='fp32,bf16', help='fp32 and/or bf16')
    parser.add_argument('--repeats', type=int, default=5, help='timed runs per scan (default)')
    parser.add_argument(
        '--paper-repeats', type=int, default=1, help='timed runs per scan for the ResNet presets'
    )
    parser.add_argument('--model', type=Path, default=None, help='trained file for default')
    parser.add_argument('--device', default='cpu', help='cpu or cuda')
    parser.add_argument('--threads', type=int, default=1, help='torch CPU threads')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == 'cuda':
        label = f'{torch.cuda.get_device_name(device)} (CUDA)'
    else:
        label = f'{platform.processor() or platform.machine()}, {args.threads} thread(s)'
    scans = load_scans()
    print(f'device: {label}; torch {torch.__version__}; scans: {[s for s, _ in scans]}')
    print(
        f'{"preset":8} {"res":>5} {"prec":5} {"thr":>4} {"best":>8} {"median":>8}  '
        f'{"grid":>6} {"tensor":>6} {"net":>8} {"post":>6} {"height":>6} {"dets":>5}'
    )
    for name in args.presets.split(','):
        config = MODEL_PRESETS[name]
        torch.manual_seed(0)
        try:
            if name == 'default' and args.model is not None:
                model = load_model(args.model, device).model
            else:
                model = TopNetDetector(config)
        except ConfigError as err:
            print(f'{name:8} skipped: {err}')
            continue
        light = config.detector.backbone == 'light'
        repeats = args.repeats if light else args.paper_repeats
        # The ResNet presets take seconds a scan on a CPU: one scan is enough there.
        preset_scans = scans if light or device.type == 'cuda' else scans[:1]
        thresholds = (0.3, 0.0) if name == 'default' else (0.3,)
        for precision in args.precision.split(','):
            if device.type == 'cuda' and precision == 'bf16':
                continue
            for thr in thresholds:
                pipe = Pipeline(model, config, device, score_thresholds=thr, precision=precision)
                best, median, stages, dets = time_pipeline(pipe, preset_scans, repeats)
                res = f'{config.grid.cell_size * 100:.0f}cm'
                print(
                    f'{name:8} {res:>5} {precision:5} {thr:4.1f} {best:8.1f} {median:8.1f}  '
                    f'{stages["grid"]:6.1f} {stages["tensor"]:6.1f} {stages["network"]:8.1f} '
                    f'{stages["postprocess"]:6.1f} {stages["heights"]:6.1f} {dets:5.0f}',
                    flush=True,
                )
        del model
    print('(ms per scan; "net" is backbone + RPN + proposals + second stage)')
    return 0


if __name__ == '__main__':
    start = time.perf_counter()
    code = main()
    print(f'(bench took {time.perf_counter() - start:.0f} s)')
    raise SystemExit(code)

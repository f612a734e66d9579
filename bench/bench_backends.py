"""The default model's pipeline per backend and precision, per stage, on one CPU thread.

Every row runs the same scans in the same process, interleaved (one scan through every
backend, then the next), so that a machine shared with other work slows them alike and the
ratios hold even where the absolute times do not. Stages, median milliseconds a scan:

- decode: sensor_msgs/PointCloud2 (x y z intensity float32) to points, as the node does;
- grid: points to the grid map (numba ray casting) and the input tensor;
- network: backbone, RPN, proposals (NMS) and second stage;
- post: decoding, thresholds, rotated NMS, heights from the grid and the height check.

Rows: torch-before (torch eager fp32 as it ran before the numba RoI crop and proposal NMS:
grid_sample crops, the NMS in numpy passes; kept as the issue's baseline), torch eager fp32
(today's path, the baseline of every ratio when torch-before is not asked for), torch eager bf16,
torch.compile fp32 (inductor, on the backbone), ONNX Runtime fp32, and ONNX Runtime int8
(dynamic, and static calibrated on --calibration scans); "same" counts the scans whose
detections equal the first row's of the same model within test_onnx_model.py's tolerance
("ref." on that row itself). Then, as a second
measure, two threads: the gridding of the next cloud overlaps the network on the current
one (a stream of every scan, --repeats times), milliseconds a scan of wall time.

``--baseline-rev REV`` adds a first row ``torch@REV``: the torch fp32 path of the code at git
revision REV (unpacked into a temporary folder, run in a worker process of its own), fed
the same scans in the same interleaving; with the revision before the issue's work it is
"today's torch path" as it ran then, every ratio taken against it.

A row ``NAME@LABEL`` runs row NAME on the model of ``--candidate LABEL=FILE`` instead (a
lighter model beside the shipped one); "same" compares only rows of the same model. Row
``onnx@LABEL`` runs a candidate that is an ONNX file as it is (an int8 copy made with other
settings, say), its quantisation read from its metadata.

    python bench/bench_backends.py [--model FILE] [--scans DIR] [--calibration DIR]
                                   [--repeats 5] [--rows torch-fp32,onnx-fp32,...]
                                   [--candidate LABEL=FILE ...] [--baseline-rev REV]
"""

from __future__ import annotations

import os

os.environ.setdefault('NUMBA_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from benchlib import cpu_name, random_scan

from msg_adapters import RosbagsFamily, make_header
from msg_adapters.pointcloud2 import from_xyzi, to_xyzi
from msg_adapters.typestore import jazzy_typestore
from topnet_ros.boxes import Boxes
from topnet_ros.detector.checkpoint import load_model
from topnet_ros.pipeline import Pipeline, default_model_path

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT.parent / 'shared' / 'kitti-samples' / 'training' / 'velodyne'
CALIBRATION = ROOT.parent / 'shared' / 'kitti-real' / 'unlabeled' / 'testing' / 'velodyne'
ROWS = (
    'torch-before',
    'torch-fp32',
    'torch-bf16',
    'compile-fp32',
    'onnx-fp32',
    'onnx-int8dyn',
    'onnx-int8st',
    'onnx',
)
STAGES = ('decode', 'grid', 'network', 'post')


def load_scans(folder: Path, limit: int) -> list[np.ndarray]:
    """(N, 4) float32 KITTI velodyne scans of ``folder``, or one synthetic scan."""
    files = sorted(folder.glob('*.bin'))[:limit] if folder.is_dir() else []
    if files:
        return [np.fromfile(p, dtype=np.float32).reshape(-1, 4) for p in files]
    print(f'(no scans at {folder}: one synthetic scan)')
    return [random_scan()]


def same_detections(a: Boxes, b: Boxes, thresholds: tuple[float, ...]) -> bool:
    """One to one within 1 mm, 1e-3 rad and 1e-4 in score, but for scores at a threshold."""
    limit = np.asarray(thresholds)

    def clear(boxes: Boxes) -> np.ndarray:
        return boxes.score > limit[boxes.label] + 1e-3

    used = np.zeros(len(b), dtype=bool)
    for i in np.flatnonzero(clear(a)):
        d = np.abs(b.data[:, [0, 1, 3, 4]] - a.data[i, [0, 1, 3, 4]]).max(axis=1)
        yaw = np.abs(np.angle(np.exp(1j * (b.data[:, 6] - a.data[i, 6]))))
        match = (b.label == a.label[i]) & (d < 1e-3) & (yaw < 1e-3) & ~used
        match &= np.abs(b.score - a.score[i]) < 1e-4
        if not match.any():
            return False
        used[int(np.flatnonzero(match)[0])] = True
    return not (clear(b) & ~used).any()


def numpy_greedy_nms_top(boxes: torch.Tensor, iou_threshold: float, max_kept: int) -> Any:
    """The RPN's greedy NMS as it ran before (one vectorised numpy pass per kept box)."""
    if len(boxes) == 0:
        return torch.zeros(0, dtype=torch.int64)
    b = boxes.detach().cpu().numpy().astype(np.float64)
    x1, y1, x2, y2 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    area = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    alive = np.ones(len(b), dtype=bool)
    keep: list[int] = []
    while len(keep) < max_kept:
        i = int(np.argmax(alive))
        if not alive[i]:
            break
        keep.append(i)
        ix = np.clip(np.minimum(x2[i], x2) - np.maximum(x1[i], x1), 0, None)
        iy = np.clip(np.minimum(y2[i], y2) - np.maximum(y1[i], y1), 0, None)
        inter = ix * iy
        union = area[i] + area - inter
        iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        alive &= iou <= iou_threshold
        alive[i] = False
    return torch.as_tensor(np.array(keep, dtype=np.int64))


@contextlib.contextmanager
def torch_before(pipe: Pipeline) -> Any:
    """The torch path before the numba crop and NMS, for the rows run inside it."""
    from topnet_ros.detector import roi_heads, rpn

    crop = getattr(pipe.model.roi_heads, 'crop', None)

    def grid_sample_crop(features: np.ndarray, grid: np.ndarray) -> np.ndarray:
        assert crop is not None
        return crop.crop_image(torch.from_numpy(features), torch.from_numpy(grid)).numpy()

    saved = rpn.greedy_nms_top, roi_heads.crop_image_numpy
    rpn.greedy_nms_top = numpy_greedy_nms_top  # type: ignore[assignment]
    roi_heads.crop_image_numpy = grid_sample_crop  # type: ignore[assignment]
    try:
        yield
    finally:
        rpn.greedy_nms_top, roi_heads.crop_image_numpy = saved


def build_rows(args: argparse.Namespace, scratch: Path) -> dict[str, Pipeline | str]:
    """Row name -> its pipeline, or why it could not be built."""
    rows: dict[str, Pipeline | str] = {}
    wanted = args.rows.split(',')
    for spec in wanted:
        name, _, label = spec.partition('@')
        try:
            if label and label not in args.candidates:
                raise ValueError(f'no --candidate {label}=FILE')
            model_file = args.candidates[label] if label else args.model
            rows[spec] = build_row(name, model_file, args, scratch / (label or 'model'))
        except Exception as err:  # a row that does not build is reported, not fatal
            rows[spec] = f'{type(err).__name__}: {str(err).splitlines()[0][:90]}'
    return rows


def build_row(name: str, model_file: Path, args: argparse.Namespace, scratch: Path) -> Any:
    """The pipeline of row ``name`` on ``model_file`` (exports go to ``scratch``)."""
    scratch.mkdir(exist_ok=True)
    onnx_path = scratch / 'model.onnx'
    if name in ('torch-fp32', 'torch-before'):
        return Pipeline.from_checkpoint(model_file, precision='fp32')
    if name == 'torch-bf16':
        return Pipeline.from_checkpoint(model_file, precision='bf16')
    if name == 'compile-fp32':
        model = load_model(model_file).model
        model.backbone = torch.compile(model.backbone)  # type: ignore[assignment]
        return Pipeline(model, model.config, precision='fp32')
    if name == 'onnx':
        if model_file.suffix.lower() != '.onnx':
            return f'row onnx runs an .onnx file as it is; {model_file} is not one'
        return Pipeline.from_checkpoint(model_file)
    if name.startswith('onnx'):
        from topnet_ros.detector.onnx_model import export_model, quantize_onnx

        if not onnx_path.exists():
            export_model(load_model(model_file).model, onnx_path)
        path = onnx_path
        if name == 'onnx-int8dyn':
            path = quantize_onnx(onnx_path, scratch / 'dyn.onnx', 'int8_dynamic')
        elif name == 'onnx-int8st':
            fp32 = Pipeline.from_checkpoint(onnx_path)
            images = [fp32(p).grid.to_tensor()[None] for p in args.calibration_scans]
            path = quantize_onnx(onnx_path, scratch / 'st.onnx', 'int8_static', images)
        if name in ('onnx-fp32', 'onnx-int8dyn', 'onnx-int8st'):
            return Pipeline.from_checkpoint(path)
    return f'unknown row (known: {", ".join(ROWS)})'


# Runs inside the unpacked revision: its own code decodes and detects the scans it is sent.
_WORKER = r"""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from msg_adapters import RosbagsFamily, make_header
from msg_adapters.pointcloud2 import from_xyzi, to_xyzi
from msg_adapters.typestore import jazzy_typestore
from topnet_ros.pipeline import Pipeline
pipe = Pipeline.from_checkpoint(sys.argv[1], precision='fp32')
family = RosbagsFamily(jazzy_typestore())
scans = np.load(sys.argv[2], allow_pickle=False)
msgs = [from_xyzi(scans[k], make_header(family, 0, 'velodyne'), family) for k in scans.files]
print('ready', flush=True)
for line in sys.stdin:
    msg = msgs[int(line)]
    t0 = time.perf_counter()
    points, _ = to_xyzi(msg)
    decode = (time.perf_counter() - t0) * 1e3
    r = pipe(points)
    t = r.timings_ms
    d = r.detections
    print(json.dumps({'times': {'decode': decode, 'grid': t['grid'] + t['tensor'],
        'network': t['network'], 'post': t['postprocess'] + t['heights'],
        'total': decode + t['total']}, 'data': d.data.tolist(), 'label': d.label.tolist(),
        'score': d.score.tolist()}), flush=True)
"""


class RevisionRow:
    """The torch fp32 pipeline of the code at a git revision, in a worker process."""

    def __init__(self, rev: str, model: Path, scans: list[np.ndarray], scratch: Path) -> None:
        tree = scratch / f'rev-{rev}'
        tree.mkdir()
        archive = subprocess.run(
            ['git', '-C', str(ROOT), 'archive', '--format=tar', rev],
            check=True,
            capture_output=True,
        ).stdout
        subprocess.run(['tar', '-x', '-C', str(tree)], input=archive, check=True)
        np.savez(scratch / 'scans.npz', *scans)
        self.proc = subprocess.Popen(
            [sys.executable, '-c', _WORKER, str(model.resolve()), str(scratch / 'scans.npz')],
            cwd=tree,
            env={**os.environ, 'PYTHONPATH': str(tree)},
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != 'ready':
            raise RuntimeError(f'revision {rev}: the worker did not start')
        self.score_thresholds = Pipeline.from_checkpoint(model).score_thresholds

    def run(self, index: int) -> tuple[dict[str, float], Boxes]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f'{index}\n')
        self.proc.stdin.flush()
        reply = json.loads(self.proc.stdout.readline())
        boxes = Boxes(
            np.asarray(reply['data'], dtype=np.float64).reshape(-1, 7),
            np.asarray(reply['label'], dtype=np.int64),
            np.asarray(reply['score'], dtype=np.float64),
        )
        return reply['times'], boxes

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=30)


def run_one(pipe: Pipeline, msg: Any, before: bool = False) -> tuple[dict[str, float], Boxes]:
    """One cloud message through decode and the pipeline: stage times (ms), detections."""
    t0 = time.perf_counter()
    points, _ = to_xyzi(msg)
    decode = (time.perf_counter() - t0) * 1e3
    with torch_before(pipe) if before else contextlib.nullcontext():
        result = pipe(points)
    pipe.recycle(result.grid)  # as the node does
    t = result.timings_ms
    times = {
        'decode': decode,
        'grid': t['grid'] + t['tensor'],
        'network': t['network'],
        'post': t['postprocess'] + t['heights'],
    }
    times['total'] = decode + t['total']
    return times, result.detections


def two_threads(pipe: Pipeline, msgs: list[Any]) -> tuple[float, float]:
    """(one thread, two threads) wall ms a cloud over the stream ``msgs``.

    Two threads: while the network runs on cloud i, a second thread decodes and grids cloud
    i + 1 (numba's kernels and ONNX Runtime / torch release the GIL).
    """

    def grid(msg: Any) -> Any:
        return _grid(pipe, to_xyzi(msg)[0])

    start = time.perf_counter()
    for msg in msgs:
        pipe.detect(grid(msg))
    one = (time.perf_counter() - start) * 1e3 / len(msgs)
    start = time.perf_counter()
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(grid, msgs[0])
        for i in range(len(msgs)):
            current = future.result()
            if i + 1 < len(msgs):
                future = pool.submit(grid, msgs[i + 1])
            pipe.detect(current)
    two = (time.perf_counter() - start) * 1e3 / len(msgs)
    return one, two


def _grid(pipe: Pipeline, points: np.ndarray) -> Any:
    from topnet_ros.grid import build_grid

    return build_grid(points, pipe.grid_spec, pipe.feature_set, sensor_height=pipe.sensor_height)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--model', type=Path, default=default_model_path())
    parser.add_argument('--scans', type=Path, default=SAMPLES, help='KITTI velodyne folder')
    parser.add_argument('--max-scans', type=int, default=3)
    parser.add_argument(
        '--calibration',
        type=Path,
        default=CALIBRATION,
        help='velodyne folder of scans to calibrate static int8 on',
    )
    parser.add_argument('--repeats', type=int, default=5, help='timed runs per scan and row')
    parser.add_argument('--rows', default=','.join(ROWS), help='comma-separated')
    parser.add_argument('--no-two-threads', action='store_true')
    parser.add_argument(
        '--baseline-rev',
        default=None,
        metavar='REV',
        help='first row: the torch fp32 path of the code at this git revision (the baseline)',
    )
    parser.add_argument(
        '--candidate',
        action='append',
        default=[],
        metavar='LABEL=FILE',
        help='another model file for rows NAME@LABEL (repeatable)',
    )
    args = parser.parse_args()
    args.candidates = {}
    for item in args.candidate:
        label, sep, file = item.partition('=')
        if not sep or not label or not file:
            parser.error(f'--candidate takes LABEL=FILE, got {item!r}')
        args.candidates[label] = Path(file)
    torch.set_num_threads(1)
    scans = load_scans(args.scans, args.max_scans)
    args.calibration_scans = load_scans(args.calibration, 16)
    family = RosbagsFamily(jazzy_typestore())
    msgs = [from_xyzi(p, make_header(family, 0, 'velodyne'), family) for p in scans]
    print(f'CPU: {cpu_name()}')
    print(
        f'torch {torch.__version__}, 1 thread; scans: {len(scans)} from {args.scans}; '
        f'{args.repeats} runs each, interleaved across rows'
    )
    with tempfile.TemporaryDirectory() as tmp:
        rows: dict[str, Any] = {}
        if args.baseline_rev:
            name = f'torch@{args.baseline_rev}'
            try:
                rows[name] = RevisionRow(args.baseline_rev, args.model, scans, Path(tmp))
            except Exception as err:  # reported, not fatal
                rows[name] = f'{type(err).__name__}: {str(err).splitlines()[0][:90]}'
        rows.update(build_rows(args, Path(tmp)))
        pipes = {k: v for k, v in rows.items() if isinstance(v, Pipeline)}
        live = {k: v for k, v in rows.items() if isinstance(v, (Pipeline, RevisionRow))}
        times: dict[str, dict[str, list[float]]] = {k: {} for k in live}
        same: dict[str, list[bool]] = {k: [] for k in live}
        first = {}  # the first row of each model: the one its other rows are compared with
        for name in live:
            first.setdefault(name.partition('@')[2] if name in pipes else '', name)
        before = {name: name.partition('@')[0] == 'torch-before' for name in pipes}

        def run_row(name: str, index: int) -> tuple[dict[str, float], Boxes]:
            row = live[name]
            if isinstance(row, RevisionRow):
                return row.run(index)
            return run_one(row, msgs[index], before[name])

        for name in live:  # warm-up: numba, oneDNN plans, inductor compilation
            for index in range(len(msgs)):
                run_row(name, index)
        for _ in range(args.repeats):
            for index in range(len(msgs)):
                base: dict[str, Boxes] = {}  # the first row's detections per model
                for name, row in live.items():
                    t, dets = run_row(name, index)
                    for key, value in t.items():
                        times[name].setdefault(key, []).append(value)
                    model = name.partition('@')[2] if name in pipes else ''
                    ref = base.setdefault(model, dets)
                    same[name].append(same_detections(ref, dets, row.score_thresholds))
        for row in live.values():
            if isinstance(row, RevisionRow):
                row.close()
        baseline = next(iter(live), None)
        print(
            f'{"backend":18} {"decode":>7} {"grid":>7} {"network":>8} {"post":>7} '
            f'{"total":>8} {"x base":>7} {"same":>6}'
        )
        base_total = statistics.median(times[baseline]['total']) if baseline else float('nan')
        for name, row in rows.items():
            if name not in live:
                print(f'{name:18} failed: {row}')
                continue
            med = {k: statistics.median(v) for k, v in times[name].items()}
            agree = f'{sum(same[name])}/{len(same[name])}'
            if first[name.partition('@')[2] if name in pipes else ''] == name:
                agree = 'ref.'  # compared with itself
            print(
                f'{name:18} {med["decode"]:7.1f} {med["grid"]:7.1f} {med["network"]:8.1f} '
                f'{med["post"]:7.1f} {med["total"]:8.1f} {base_total / med["total"]:6.2f}x '
                f'{agree:>6}'
            )
        if not args.no_two_threads:
            stream = msgs * args.repeats
            print(
                f'two threads (gridding of the next cloud beside the network), stream of '
                f'{len(stream)} clouds, wall ms a cloud:'
            )
            streams = {}
            for name in pipes:
                kind = name.partition('@')[0]
                if kind in ('torch-before', 'torch-fp32', 'onnx-fp32', 'onnx-int8st', 'onnx'):
                    with torch_before(pipes[name]) if before[name] else contextlib.nullcontext():
                        streams[name] = two_threads(pipes[name], stream)
            # Against the baseline's own one-thread stream, or its median scan (a revision row).
            base_one = streams[baseline][0] if baseline in streams else base_total
            for name, (one, two) in streams.items():
                print(
                    f'  {name:16} one thread {one:7.1f}   two threads {two:7.1f}   '
                    f'{one / two:4.2f}x its one thread, {base_one / two:4.2f}x {baseline} '
                    f'on one'
                )
    print(f'(ms per scan, medians; "x base": {baseline} total / row total, same run)')
    return 0


if __name__ == '__main__':
    start = time.perf_counter()
    code = main()
    print(f'(bench took {time.perf_counter() - start:.0f} s)')
    raise SystemExit(code)

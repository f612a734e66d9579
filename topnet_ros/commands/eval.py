"""``topnet eval``: the KITTI BEV metric over result files, a model run or a replayed bag.

The metric itself lives in :mod:`topnet_ros.evaluate`; this module reads result folders and
prints, writes and plots what it computes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from topnet_ros.data.kitti import (
    KittiObject,
    list_frames,
    parse_label_line,
    read_label,
    read_text_file,
)
from topnet_ros.errors import DataError, TopnetError, writing
from topnet_ros.evaluate import (
    DIFFICULTIES,
    KITTI_CLASSES,
    accuracy_vs_iou,
    evaluate,
    plot_accuracy_vs_iou,
)
from topnet_ros.recall import count_detections, counts_table


def _lowest_scores(det: list[list[KittiObject]]) -> dict[str, float]:
    """Per KITTI class, the lowest score among the detections (0 where there are none)."""
    lowest = dict.fromkeys(KITTI_CLASSES, 0.0)
    for cls in KITTI_CLASSES:
        scores = [d.score or 0.0 for frame in det for d in frame if d.type == cls]
        lowest[cls] = min(scores) if scores else 0.0
    return lowest


# ---------------------------------------------------------------------------------------------
# Result folders


def read_result_file(path: Path) -> list[KittiObject]:
    """A result file: label lines with a 16th field, the score (the devkit reads no other)."""
    text = read_text_file(path, 'result')
    objects = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        obj = parse_label_line(line, f'{path}:{lineno}')
        if obj.score is None:
            raise DataError(f'{path}:{lineno}: a result line needs a 16th field, the score')
        objects.append(obj)
    return objects


def read_frames(
    label_dir: str | Path, result_dir: str | Path, imageset: str | Path | None = None
) -> tuple[list[str], list[list[KittiObject]], list[list[KittiObject]]]:
    """Ground truth and detections of the frames in ``label_dir``.

    The frames are the label files (or those of ``imageset``, looked up as in
    :func:`~topnet_ros.data.kitti.list_frames` from the label folder's split folder); a frame
    without a result file has no detections.

    Returns:
        (frame ids, ground-truth frames, detection frames).
    """
    label_dir, result_dir = Path(label_dir), Path(result_dir)
    if not label_dir.is_dir():
        raise DataError(f'{label_dir}: label folder not found')
    if not result_dir.is_dir():
        raise DataError(f'{result_dir}: result folder not found')
    if imageset is None:
        frames = sorted(p.stem for p in label_dir.glob('*.txt'))
    else:
        frames = list_frames(label_dir.parent, imageset)
    if not frames:
        raise DataError(f'{label_dir}: no label files (*.txt)')
    gt, det = [], []
    for frame in frames:
        gt.append(read_label(label_dir / f'{frame}.txt'))
        result = result_dir / f'{frame}.txt'
        det.append(read_result_file(result) if result.is_file() else [])
    return frames, gt, det


# ---------------------------------------------------------------------------------------------
# topnet eval


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``topnet eval``."""
    src = parser.add_argument_group('what to score (one of)')
    src.add_argument(
        '--gt',
        metavar='LABEL_DIR',
        type=Path,
        help='ground-truth label_2 folder: its label files are the frames',
    )
    src.add_argument(
        '--results',
        metavar='RESULT_DIR',
        type=Path,
        help='result files (KITTI label lines with a score); a missing file means no detections',
    )
    src.add_argument(
        '--data',
        metavar='KITTI_DIR',
        type=Path,
        help='run a model on a KITTI root or split folder first',
    )
    src.add_argument(
        '--model',
        metavar='CKPT',
        help="model file or checkpoint for --data ('default', 'default-int8': the shipped ones)",
    )
    src.add_argument('--bag', metavar='BAG', type=Path, help='score a replayed rosbag2 bag')
    parser.add_argument(
        '--split',
        metavar='NAME|FILE',
        help="image set: 'val' (ImageSets/val.txt of the KITTI root) or a file "
        'of frame ids; default every frame',
    )
    out = parser.add_argument_group('output')
    out.add_argument(
        '--json',
        metavar='FILE',
        type=Path,
        help='write {"Car": {"bev": {"ap11": [E, M, H], "ap40": [...]}}, ...} (percent)',
    )
    out.add_argument(
        '--curve',
        metavar='PNG',
        type=Path,
        help='write the accuracy-versus-IoU figure (paper Figure 3)',
    )
    out.add_argument(
        '--curve-difficulty',
        choices=DIFFICULTIES,
        default='easy',
        help='difficulty of the curve (default easy, as in the paper)',
    )
    out.add_argument(
        '--curve-metric',
        choices=('ap11', 'ap40'),
        default='ap11',
        help='AP of the curve (default ap11, as in the paper)',
    )
    out.add_argument(
        '--replicate',
        type=int,
        default=1,
        metavar='N',
        help='score the labels and detections N times over (e.g. 40 for a set '
        "with under 41 objects of a class, whose AP the devkit's 41 recall "
        'samples would cap)',
    )
    from topnet_ros.commands.predict import add_data_arguments  # beside their code

    add_data_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """``topnet eval``: score, print the table, write the JSON and the curve."""
    if args.replicate < 1:
        raise TopnetError(f'--replicate must be >= 1, got {args.replicate}')
    counts = None
    if args.bag is not None:
        from topnet_ros.commands.bag_eval import read_bag_frames  # lazily: rosbags

        what, frames, gt, det = read_bag_frames(args.bag, args.split)
        print(what)
        counts = count_detections(gt, det, _lowest_scores(det))
        counts_what = 'of every detection in the bag'
    elif args.data is not None:
        from topnet_ros.commands.predict import predict_for_eval  # lazily: the model

        ran = predict_for_eval(args)
        if ran.gt is None:
            return 0  # a split without labels (KITTI testing): result files only
        what, frames, gt, det, counts = ran.what, ran.ids, ran.gt, ran.det, ran.counts
        print(what)
        counts_what = "at the model's publishing thresholds"
    elif args.model is not None:
        raise TopnetError('topnet eval --model needs --data KITTI_DIR (the frames to run on)')
    else:
        if args.gt is None or args.results is None:
            raise TopnetError(
                'topnet eval needs --gt LABEL_DIR and --results RESULT_DIR, or '
                '--data KITTI_DIR [--model CKPT]'
            )
        frames, gt, det = read_frames(args.gt, args.results, args.split)
        print(f'{len(frames)} frames from {args.gt}, detections from {args.results}')
        unscored = {p.stem for p in args.results.glob('*.txt')} - set(frames)
        if unscored:
            print(
                f'note: {len(unscored)} result files have no frame among these labels; not scored'
            )
        counts = count_detections(gt, det, _lowest_scores(det))
        counts_what = 'of every detection in the result files'
    if args.replicate > 1:
        print(
            f'labels and detections replicated {args.replicate}x for AP, so that the '
            f"devkit's 41 recall samples do not cap classes with few objects"
        )
    result = evaluate(gt * args.replicate, det * args.replicate)
    print(result.table())
    if counts:
        print(counts_table(counts, counts_what))
    if args.json is not None:
        with writing(args.json, 'the scores'):
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(result.to_json_dict(), indent=2) + '\n')
        print(f'wrote {args.json}')
    if args.curve is not None:
        curves = accuracy_vs_iou(gt, det)
        plot_accuracy_vs_iou(curves, args.curve, args.curve_difficulty, args.curve_metric)
        d = DIFFICULTIES.index(args.curve_difficulty)
        print(f'{args.curve_metric.upper()} ({args.curve_difficulty}) vs IoU:')
        print('  IoU  ' + ' '.join(f'{c:>10}' for c in KITTI_CLASSES))
        for iou, r in curves.items():
            values = ' '.join(
                f'{getattr(r.classes[c], args.curve_metric)[d]:>10.2f}' for c in KITTI_CLASSES
            )
            print(f'  {iou:.2f} {values}')
        print(f'wrote {args.curve}')
    sys.stdout.flush()
    return 0

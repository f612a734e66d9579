"""A model over the frames of a KITTI-format split: detections, result files, evaluation.

``topnet eval --data KITTI_DIR [--split NAME|FILE] [--model CKPT] [--results-out DIR]`` and
the validation of ``topnet train`` both come here. Frames are gridded in DataLoader worker
processes (optionally from an on-disk grid cache); the detector runs through the same
:class:`~topnet_ros.pipeline.Pipeline` the node and bag replay use; each detection becomes a
KITTI result line whose 2D box is the projection of its 3D box into image_2, clipped to the
image, as the metric needs it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from topnet_ros.data.dataset import GridFrame, GridFrameDataset
from topnet_ros.data.kitti import (
    KittiObject,
    boxes_to_objects,
    list_frames,
    resolve_split_dir,
    write_label,
)
from topnet_ros.errors import ConfigError, DataError
from topnet_ros.evaluate import KITTI_CLASSES
from topnet_ros.pipeline import (
    PRECISIONS,
    Pipeline,
    class_thresholds,
    model_path_of,
)
from topnet_ros.recall import ClassCounts, count_detections, merge_counts


def _unbatched(frame: GridFrame) -> GridFrame:
    return frame


def frame_loader(dataset: GridFrameDataset, workers: int = 0) -> torch.utils.data.DataLoader:
    """Frames one at a time, in order, gridded by ``workers`` processes (0: in this one)."""
    if workers < 0:
        raise ConfigError(f'workers must be >= 0, got {workers}')
    # With batch_size=None collate_fn gets one frame, not the list torch's stubs say.
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=None,
        shuffle=False,
        num_workers=workers,
        collate_fn=_unbatched,  # type: ignore[arg-type]
        generator=torch.Generator().manual_seed(0),  # leaves torch's global RNG alone
    )


def detect_frames(
    pipeline: Pipeline, frames: Iterable[GridFrame]
) -> Iterator[tuple[GridFrame, list[KittiObject]]]:
    """Each frame with its detections as result-file objects (2D boxes in image_2)."""
    for frame in frames:
        boxes = pipeline.detect(frame.grid)
        yield frame, boxes_to_objects(boxes, frame.calib, pipeline.class_names)


def predict_split(
    pipeline: Pipeline,
    split_dir: str | Path,
    frame_ids: list[str],
    *,
    labels: bool = True,
    workers: int = 0,
    cache_dir: str | Path | None = None,
    results_out: str | Path | None = None,
    progress: bool = True,
) -> tuple[list[str], list[list[KittiObject]], list[list[KittiObject]]]:
    """Run ``pipeline`` over frames of a split, writing result files if asked.

    Args:
        pipeline: the model (its grid, features and classes decide the gridding).
        split_dir: the KITTI split folder (velodyne/, calib/, label_2/).
        frame_ids: the frames, in order.
        labels: read label_2/ for the ground truth (False for the testing split).
        workers: gridding processes.
        cache_dir: on-disk grid cache (see GridCache).
        results_out: write ``<frame>.txt`` result files here (one per frame, empty when the
            frame has no detections).
        progress: draw a progress bar.

    Returns:
        (frame ids, ground-truth objects per frame (empty lists without labels),
        detections per frame).
    """
    from topnet_ros.commands.progress import Progress

    dataset = GridFrameDataset(
        split_dir,
        frame_ids,
        spec=pipeline.grid_spec,
        features=pipeline.feature_set,
        labels=labels,
        cache_dir=cache_dir,
        sensor_height=pipeline.sensor_height,
    )
    out_dir = None if results_out is None else Path(results_out)
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DataError(f'{out_dir}: cannot create the results folder: {err}') from None
    ids, gt, det = [], [], []
    with Progress(len(frame_ids), 'frames', desc='detect', enabled=progress) as bar:
        for frame, objects in detect_frames(pipeline, frame_loader(dataset, workers)):
            ids.append(frame.frame_id)
            gt.append(list(frame.objects))
            det.append(objects)
            if out_dir is not None:
                write_label(out_dir / f'{frame.frame_id}.txt', objects)
            bar.update(1, boxes=len(objects))
    return ids, gt, det


# ---------------------------------------------------------------------------------------------
# The --data path of topnet eval


# The lowest score ``topnet eval --data`` keeps by default: AP wants every recall level, so
# the model's publishing thresholds (a node matter) do not apply; the README's figures are
# measured at this floor.
EVAL_SCORE_FLOOR = 0.05


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags ``topnet eval --data`` adds (beside --data, --model, --split)."""
    group = parser.add_argument_group('running a model (--data)')
    group.add_argument(
        '--fold',
        nargs=2,
        action='append',
        metavar=('SPLIT', 'MODEL'),
        help='cross-validation: run MODEL on the frames of SPLIT (an image set '
        'file); repeat per fold, the folds are scored together',
    )
    group.add_argument(
        '--results-out',
        metavar='DIR',
        type=Path,
        help='write the KITTI result files of the run here',
    )
    group.add_argument('--device', default='auto', help='cpu, cuda or auto (default)')
    group.add_argument(
        '--precision',
        choices=PRECISIONS,
        default='auto',
        help='auto: bf16 on a CPU with native bf16, else fp32',
    )
    group.add_argument('--workers', type=int, default=2, help='gridding processes (2)')
    group.add_argument(
        '--grid-cache',
        metavar='DIR',
        type=Path,
        help="keep the frames' grids here for the next run",
    )
    group.add_argument('--threads', type=int, default=1, help='torch threads (1)')
    group.add_argument(
        '--score-threshold',
        type=float,
        default=None,
        metavar='T',
        help=f'keep detections scoring at least T for AP (default '
        f'{EVAL_SCORE_FLOOR}, so that AP sees every recall level; the '
        f"counts use the model's publishing thresholds)",
    )
    group.add_argument(
        '--no-height-gate',
        action='store_true',
        help='keep detections of implausible height for their class (the '
        "model config's class_max_heights_m, class_min_spans_m)",
    )


@dataclass
class ModelRun:
    """What ``topnet eval --data`` ran: a line saying so, the frames, their ground truth
    (None for a split without label_2/), the detections, and the counts of found objects and
    false positives at each model's publishing thresholds (None without labels)."""

    what: str
    ids: list[str]
    gt: list[list[KittiObject]] | None
    det: list[list[KittiObject]]
    counts: dict[str, ClassCounts] | None


def _publishing(pipeline: Pipeline) -> dict[str, float]:
    return {
        c: t
        for c, t in zip(pipeline.class_names, pipeline.score_thresholds, strict=True)
        if c in KITTI_CLASSES
    }


def predict_for_eval(args: argparse.Namespace) -> ModelRun:
    """``topnet eval --data``: run the model (or each fold's), write result files, hand back
    what to score."""
    if args.threads < 1:
        raise ConfigError(f'--threads must be >= 1, got {args.threads}')
    torch.set_num_threads(args.threads)
    split_dir = resolve_split_dir(args.data)
    if args.fold:
        if args.model is not None or args.split is not None:
            raise ConfigError(
                '--fold SPLIT MODEL gives the frames and the model of each fold: '
                'leave --model and --split out'
            )
        runs = [(split, model_path_of(model)) for split, model in args.fold]
    else:
        runs = [(args.split, model_path_of(args.model if args.model is not None else 'default'))]
    for _, model in runs:
        if not model.is_file():
            raise DataError(
                f'model {model} does not exist (train one with topnet train, or give a model file)'
            )
    labels = (split_dir / 'label_2').is_dir()
    if not labels and args.results_out is None:
        raise DataError(
            f'{split_dir} has no label_2/ to score against; give --results-out '
            f'DIR to write the result files'
        )
    floor = EVAL_SCORE_FLOOR if args.score_threshold is None else args.score_threshold
    ids: list[str] = []
    gt: list[list[KittiObject]] = []
    det: list[list[KittiObject]] = []
    counts = []
    names = []
    for split, model in runs:
        pipeline = Pipeline.from_checkpoint(
            model,
            args.device,
            precision=args.precision,
            tuned_thresholds=True,
            height_gate=not args.no_height_gate,
        )
        published = _publishing(pipeline)
        pipeline.score_thresholds = class_thresholds(floor, pipeline.class_names, floor)
        frame_ids = list_frames(split_dir, split)
        part_ids, part_gt, part_det = predict_split(
            pipeline,
            split_dir,
            frame_ids,
            labels=labels,
            workers=args.workers,
            cache_dir=args.grid_cache,
            results_out=args.results_out,
            progress=not getattr(args, 'no_progress', False),
        )
        ids += part_ids
        gt += part_gt
        det += part_det
        if labels:
            counts.append(count_detections(part_gt, part_det, published))
        names.append(f'{model} (preset {pipeline.model_config.name!r})')
    n_det = sum(len(d) for d in det)
    what = (
        f'{len(ids)} frames of {split_dir}, '
        + (f'model {names[0]}' if len(names) == 1 else f'{len(names)} folds: ' + ', '.join(names))
        + f' on {pipeline.device}: {n_det} detections scoring {floor:g} or more'
    )
    if args.results_out is not None:
        what += f'; result files in {args.results_out}'
    if not labels:
        print(what)
        print(f'{split_dir} has no label_2/: nothing to score')
        sys.stdout.flush()
        return ModelRun(what, ids, None, det, None)
    return ModelRun(what, ids, gt, det, merge_counts(counts))

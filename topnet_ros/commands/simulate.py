"""``topnet simulate``: a synthetic KITTI-format data set from the LiDAR street simulator.

The simulator is :mod:`topnet_ros.data.simulate`; this module parses the flags and draws the
progress bar.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from topnet_ros.commands.progress import Progress
from topnet_ros.data.sim.scene import TABLE_I_FREQUENCY
from topnet_ros.data.simulate import SimConfig, simulate_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``topnet simulate``."""
    parser.add_argument('out', type=Path, help='output folder (KITTI object layout)')
    parser.add_argument('--frames', type=int, default=100, help='number of frames (100)')
    parser.add_argument('--seed', type=int, default=0, help='data set seed (0)')
    parser.add_argument('--jobs', type=int, default=1, help='worker processes (1)')
    parser.add_argument('--start', type=int, default=0, help='index of the first frame (0)')
    parser.add_argument(
        '--val-fraction',
        type=float,
        default=0.2,
        help='share of frames in ImageSets/val.txt (0.2)',
    )
    parser.add_argument('--resume', action='store_true', help='skip frames already written')
    parser.add_argument(
        '--class-frequency',
        type=parse_class_frequency,
        default=None,
        metavar='CLASS=W,...',
        help='relative class frequencies to change, e.g. Pedestrian=25,Cyclist=15 '
        "(default: the paper's Table I; a training set may boost rare "
        'classes, a validation set should not)',
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def parse_class_frequency(text: str) -> dict[str, float]:
    """'Pedestrian=25,Cyclist=15' -> {'Pedestrian': 25.0, 'Cyclist': 15.0} (checked)."""
    out: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(','))):
        name, sep, value = item.partition('=')
        if not sep or name not in TABLE_I_FREQUENCY:
            raise argparse.ArgumentTypeError(
                f'{item!r}: expected CLASS=WEIGHT with CLASS one of {list(TABLE_I_FREQUENCY)}'
            )
        try:
            weight = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{item!r}: {value!r} is not a number') from None
        if not weight >= 0:
            raise argparse.ArgumentTypeError(f'{item!r}: a weight must be >= 0')
        out[name] = weight
    return out


def config_with_class_frequency(changes: dict[str, float] | None) -> SimConfig | None:
    """The default SimConfig with some class frequencies changed (None: no change)."""
    if not changes:
        return None
    base = SimConfig()
    frequency = {**base.scene.class_frequency, **changes}
    return replace(base, scene=replace(base.scene, class_frequency=frequency))


def run(args: argparse.Namespace) -> int:
    """Run ``topnet simulate``."""
    with Progress(args.frames, 'frames', desc='simulate', enabled=not args.no_progress) as bar:
        split_dir = simulate_dataset(
            args.out,
            args.frames,
            args.seed,
            jobs=args.jobs,
            start=args.start,
            val_fraction=args.val_fraction,
            resume=args.resume,
            config=config_with_class_frequency(args.class_frequency),
            on_frames=bar.update,
        )
    print(f'wrote {args.frames} frames to {split_dir}')
    return 0

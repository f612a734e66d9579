"""``topnet export CHECKPOINT OUTPUT``: a training checkpoint as a small model file."""

from __future__ import annotations

import argparse
from pathlib import Path

from topnet_ros.detector.checkpoint import export_checkpoint, load_model


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``topnet export``."""
    parser.add_argument('checkpoint', type=Path, help='training checkpoint (e.g. last.pt)')
    parser.add_argument('output', type=Path, help='model file to write (weights and config)')
    parser.add_argument('--note', default=None, help='free text stored in the metadata')


def run(args: argparse.Namespace) -> int:
    """``topnet export CHECKPOINT OUTPUT``: write the model file and say what it holds."""
    extra = {'note': args.note} if args.note else None
    out = export_checkpoint(args.checkpoint, args.output, extra)
    loaded = load_model(out)
    size_mb = out.stat().st_size / 1e6
    config = loaded.config
    print(f'{out}: model {config.name!r}, {config.features} at {config.grid.cell_size} m, '
          f'classes {list(config.class_names)}, {size_mb:.1f} MB')  # fmt: skip
    return 0

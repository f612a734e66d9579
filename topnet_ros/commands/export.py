"""``topnet export MODEL OUTPUT``: a training checkpoint as a small model file, or as ONNX.

The output's suffix picks the format: ``.onnx`` writes an ONNX graph for ONNX Runtime or
TensorRT with the configuration in its metadata (topnet_ros.detector.onnx_model; needs the
``onnx`` extra), any other suffix a torch model file (weights and configuration, ``.pt``).
The input is a model file or a training checkpoint.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from topnet_ros.detector.checkpoint import export_checkpoint, load_model


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``topnet export``."""
    parser.add_argument('checkpoint', type=Path, help='model file or training checkpoint')
    parser.add_argument(
        'output', type=Path, help='file to write: .onnx (ONNX), else a torch model file (.pt)'
    )
    parser.add_argument('--note', default=None, help='free text stored in the metadata')


def run(args: argparse.Namespace) -> int:
    """``topnet export CHECKPOINT OUTPUT``: write the model file and say what it holds."""
    extra = {'note': args.note} if args.note else None
    loaded: Any
    if args.output.suffix.lower() == '.onnx':
        from topnet_ros.detector.onnx_model import export_checkpoint_onnx, read_onnx

        out = export_checkpoint_onnx(args.checkpoint, args.output, extra)
        loaded = read_onnx(out)
    else:
        out = export_checkpoint(args.checkpoint, args.output, extra)
        loaded = load_model(out)
    size_mb = out.stat().st_size / 1e6
    config = loaded.config
    print(
        f'{out}: model {config.name!r}, {config.features} at {config.grid.cell_size} m, '
        f'classes {list(config.class_names)}, {size_mb:.1f} MB'
    )
    return 0

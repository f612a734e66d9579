"""Which of the paper's presets export to ONNX: net3's Inception v2 does, net2's R-FCN not."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from topnet_ros.config import GridSpec, model_preset
from topnet_ros.detector.model import TopNetDetector
from topnet_ros.errors import ConfigError

pytest.importorskip('onnxruntime')
from topnet_ros.detector.onnx_model import export_model, load_onnx_model

SPEC = GridSpec((0.0, 24.0), (-12.0, 12.0), 0.15)  # 160 x 160 cells, 10 x 10 at stride 16


def _model(preset: str) -> TopNetDetector:
    torch.manual_seed(0)
    return TopNetDetector(dataclasses.replace(model_preset(preset), grid=SPEC)).eval()


@pytest.mark.slow
def test_net3_exports_and_computes_what_torch_does(tmp_path: Path) -> None:
    model = _model('net3')
    path = export_model(model, tmp_path / 'net3.onnx')
    image = torch.randn(1, model.in_channels, *SPEC.shape)
    with torch.no_grad():
        expected = model(image)
    got = load_onnx_model(path)(image)
    assert got.rois.rois.shape == expected.rois.rois.shape and len(got.rois.rois) > 0
    torch.testing.assert_close(got.rois.rois, expected.rois.rois, rtol=1e-4, atol=1e-3)
    for name in ('cls_logits', 'axis_deltas', 'rotated_deltas'):
        a, b = getattr(got.roi, name), getattr(expected.roi, name)
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3, msg=name)


def test_net2_is_refused_in_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match='R-FCN') as err:
        export_model(_model('net2'), tmp_path / 'net2.onnx')
    assert '\n' not in str(err.value)
    assert not (tmp_path / 'net2.onnx').exists()

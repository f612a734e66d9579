"""Anchors on the feature grid, against positions and extents computed by hand."""

from __future__ import annotations

import math
from typing import Any

import pytest
import torch

from topnet_ros.config import GridSpec
from topnet_ros.detector.anchors import AnchorGenerator, feature_shape
from topnet_ros.detector.backbone import LightBackbone, ResNetTrunk
from topnet_ros.errors import ConfigError

PAPER_SIZES = (1.75, 2.5, 9.0, 22.0)
PAPER_RATIOS = (1.0, 2.0, 0.5)


def paper_anchors(cell_size: float = 0.15) -> AnchorGenerator:
    return AnchorGenerator(PAPER_SIZES, PAPER_RATIOS, 16, GridSpec.preset(cell_size))


def test_paper_grid_has_25_by_25_locations_of_12_anchors() -> None:
    gen = paper_anchors()
    assert gen.shape == (25, 25)
    assert gen.per_location == 12
    assert gen.anchors().shape == (25 * 25 * 12, 4)
    assert len(gen) == 7500


def test_first_anchor_by_hand() -> None:
    # Feature cell (0, 0) spans 2.4 m x 2.4 m from (0, -30): centre (1.2, -28.8); size 1.75,
    # ratio 1:1 -> 1.75 m square.
    a = paper_anchors().anchors()
    expected = torch.tensor([1.2 - 0.875, -28.8 - 0.875, 1.2 + 0.875, -28.8 + 0.875])
    torch.testing.assert_close(a[0], expected)


def test_ratio_two_is_longer_along_x() -> None:
    a = paper_anchors().anchors()
    # Index 1: size 1.75, ratio 2 -> 1.75 sqrt 2 = 2.474874 m along x, 1.237437 m along y.
    hx, hy = 1.75 * math.sqrt(2) / 2, 1.75 / math.sqrt(2) / 2
    expected = torch.tensor([1.2 - hx, -28.8 - hy, 1.2 + hx, -28.8 + hy])
    torch.testing.assert_close(a[1], expected)


def test_anchor_order_is_row_col_size_ratio() -> None:
    a = paper_anchors().anchors()
    # Row 3, column 5, size 9 (third), ratio 1:2 (third): index (3 * 25 + 5) * 12 + 2 * 3 + 2.
    k = (3 * 25 + 5) * 12 + 2 * 3 + 2
    cx, cy = 3.5 * 2.4, -30.0 + 5.5 * 2.4  # 8.4, -16.8
    hx, hy = 9 * math.sqrt(0.5) / 2, 9 / math.sqrt(0.5) / 2  # 3.18198, 6.36396
    expected = torch.tensor([cx - hx, cy - hy, cx + hx, cy + hy])
    torch.testing.assert_close(a[k], expected)


def test_areas_are_size_squared() -> None:
    a = paper_anchors().anchors()[:12]
    area = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    expected = torch.tensor([s * s for s in PAPER_SIZES for _ in PAPER_RATIOS])
    torch.testing.assert_close(area, expected)


def test_ten_centimetre_grid_rounds_up_and_last_centre_is_the_border() -> None:
    # 600 cells / 16 = 37.5 -> 38 feature rows; the last centre is (37 + 0.5) * 1.6 = 60.0 m.
    gen = paper_anchors(0.10)
    assert gen.shape == (38, 38)
    centres = gen.centres()
    assert centres[-1, 0].item() == pytest.approx(60.0)
    assert centres[-1, 1].item() == pytest.approx(30.0)


@pytest.mark.parametrize('bad', [dict(sizes_m=()), dict(ratios=(0.0,)), dict(sizes_m=(-1.0,))])
def test_bad_anchor_parameters_are_refused(bad: dict) -> None:
    args: dict[str, Any] = dict(
        sizes_m=PAPER_SIZES, ratios=PAPER_RATIOS, stride=16, spec=GridSpec()
    )
    args.update(bad)
    with pytest.raises(ConfigError):
        AnchorGenerator(**args)


@pytest.mark.parametrize(
    'spec',
    [GridSpec((0.0, 12.15), (-6.0, 6.0), 0.15), GridSpec((0.0, 9.6), (-4.8, 4.95), 0.15)],
    ids=['81x80', '64x65'],
)
def test_backbones_give_the_feature_shape_the_anchors_assume(spec: GridSpec) -> None:
    x = torch.zeros(1, 5, *spec.shape)
    with torch.no_grad():
        for stride in (8, 16):
            light = LightBackbone(5, (4, 4, 8, 8), (0, 1, 1, 1), 8, stride).eval()
            assert tuple(light(x).shape[-2:]) == feature_shape(spec, stride)
        trunk = ResNetTrunk('resnet18', 5).eval()
        assert tuple(trunk(x).shape[-2:]) == feature_shape(spec, 16)

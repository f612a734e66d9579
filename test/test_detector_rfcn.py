"""R-FCN's second stage: position-sensitive pooling and heads against a plain per-bin reference."""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import pytest
import torch
from torch import nn

from topnet_ros.config import GridSpec
from topnet_ros.detector import box_ops
from topnet_ros.detector.box_coder import AxisAlignedCoder, RotatedCoder
from topnet_ros.detector.matcher import Matcher
from topnet_ros.detector.postprocess import Postprocessor
from topnet_ros.detector.rfcn import PSPredictor, PSRoIPool, RFCNHeads
from topnet_ros.detector.roi_heads import RoIBatch, RoITraining
from topnet_ros.detector.sampler import BalancedSampler
from topnet_ros.detector.targets import FrameTargets
from topnet_ros.errors import ConfigError

SPEC = GridSpec((0.0, 24.0), (-12.0, 12.0), 0.15)  # 160 x 160 cells; 10 x 10 at stride 16
STEP_M = 16 * 0.15  # a feature cell, metres
B1_WEIGHTS = (10.0, 10.0, 5.0, 5.0, 5.0, 5.0)
# Inside the map, across its edge (partly outside: zeros there), long and thin, tiny.
ROIS = torch.tensor(
    [
        [4.0, -6.0, 10.0, 1.0],
        [-1.0, 8.0, 3.0, 13.5],
        [15.0, -3.0, 22.5, -2.0],
        [12.1, 0.3, 12.9, 0.9],
    ]
)
PER_IMAGE = (3, 1)


def bilinear(image: np.ndarray, u: float, v: float) -> np.ndarray:
    """(C, H, W) sampled at feature coordinates (u, v) (cell (r, c) spans [r, r + 1)),
    bilinear between cell centres, 0 beyond the map."""
    p, q = u - 0.5, v - 0.5
    r0, c0 = math.floor(p), math.floor(q)
    out = np.zeros(image.shape[0])
    for r, wr in ((r0, 1 - (p - r0)), (r0 + 1, p - r0)):
        for c, wc in ((c0, 1 - (q - c0)), (c0 + 1, q - c0)):
            if 0 <= r < image.shape[1] and 0 <= c < image.shape[2]:
                out += wr * wc * image[:, r, c]
    return out


def reference_pool(
    maps: np.ndarray, rois: np.ndarray, per_image: tuple[int, ...], crop: int, bins: int
) -> np.ndarray:
    """Position-sensitive pooling one RoI, bin and sample at a time: (R, C)."""
    m = crop // bins
    channels = maps.shape[1] // (bins * bins)
    images = np.repeat(np.arange(len(per_image)), per_image)
    out = np.zeros((len(rois), channels))
    for r, (x1, y1, x2, y2) in enumerate(rois):
        votes = []
        for i in range(bins):  # along x, the rows
            for j in range(bins):  # along y, the columns
                g = i * bins + j
                group = maps[images[r], g * channels : (g + 1) * channels]
                total = np.zeros(channels)
                for a in range(m):
                    for b in range(m):
                        x = x1 + (i * m + a + 0.5) * (x2 - x1) / crop
                        y = y1 + (j * m + b + 0.5) * (y2 - y1) / crop
                        u = (x - SPEC.x_range[0]) / STEP_M
                        v = (y - SPEC.y_range[0]) / STEP_M
                        total += bilinear(group, u, v)
                votes.append(total / (m * m))
        out[r] = np.mean(votes, axis=0)
    return out


@pytest.mark.parametrize(('crop', 'bins'), [(18, 3), (8, 2), (5, 1)])
def test_pool_matches_a_plain_per_bin_reference(crop: int, bins: int) -> None:
    torch.manual_seed(0)
    maps = torch.randn(2, bins * bins * 4, 10, 10)
    got = PSRoIPool(SPEC, 16, crop, bins)(maps, ROIS, PER_IMAGE)
    assert got.shape == (4, 4) and got.dtype == torch.float32
    want = reference_pool(maps.double().numpy(), ROIS.double().numpy(), PER_IMAGE, crop, bins)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)


def test_each_bin_reads_its_own_channel_group() -> None:
    # Group i 3 + j is 1 in feature cell (2 + i, 4 + j) only. An RoI over exactly the cells
    # 2-4 x 4-6 with one sample per bin (crop 3) at its cell's centre: bin (i, j) reads group
    # i 3 + j there and finds its 1, so the RoI scores 1.
    maps = torch.zeros(1, 9, 10, 10)
    for i in range(3):
        for j in range(3):
            maps[0, i * 3 + j, 2 + i, 4 + j] = 1.0
    roi = torch.tensor([[2 * STEP_M, -12.0 + 4 * STEP_M, 5 * STEP_M, -12.0 + 7 * STEP_M]])
    pool = PSRoIPool(SPEC, 16, 3, 3)
    assert pool(maps, roi, (1,)).item() == pytest.approx(1.0)
    # With the groups transposed (group i 3 + j holding bin (j, i)'s 1) only the three
    # diagonal bins find theirs.
    transposed = maps.view(1, 3, 3, 10, 10).transpose(1, 2).reshape(1, 9, 10, 10)
    assert pool(transposed, roi, (1,)).item() == pytest.approx(1 / 3)


def test_pool_is_differentiable_and_handles_images_without_rois() -> None:
    maps = torch.randn(3, 9 * 2, 10, 10, requires_grad=True)
    out = PSRoIPool(SPEC, 16, 6, 3)(maps, ROIS[:2], (0, 2, 0))
    out.sum().backward()
    assert maps.grad is not None
    assert maps.grad[0].abs().sum() == 0 and maps.grad[2].abs().sum() == 0
    assert maps.grad[1].abs().sum() > 0
    empty = PSRoIPool(SPEC, 16, 6, 3)(maps.detach(), torch.zeros((0, 4)), (0, 0, 0))
    assert empty.shape == (0, 2)


def test_pool_refuses_sizes_that_do_not_split() -> None:
    with pytest.raises(ConfigError, match='multiple of the bins'):
        PSRoIPool(SPEC, 16, 14, 3)
    with pytest.raises(ValueError, match='groups'):
        PSRoIPool(SPEC, 16, 18, 3)(torch.zeros(1, 10, 10, 10), ROIS[:1], (1,))


def rfcn_heads(heading: bool, crop: int = 18, bins: int = 3) -> RFCNHeads:
    coder = RotatedCoder('B1', B1_WEIGHTS)
    conv5 = nn.Conv2d(8, 12, 3, padding=1)  # stands in for ResNet conv5
    return RFCNHeads(
        conv5,
        PSPredictor(12, 16, bins, 3, coder.code_size, heading),
        PSRoIPool(SPEC, 16, crop, bins),
        RoITraining(
            Matcher(0.5, 0.5, force_match=False),
            BalancedSampler(64, 0.25),
            AxisAlignedCoder(),
            coder,
            True,
        ),
    )


@pytest.mark.parametrize('heading', [True, False])
def test_heads_pool_every_output_per_bin_rotated_codes_included(heading: bool) -> None:
    torch.manual_seed(0)
    heads = rfcn_heads(heading).eval()
    for layer in (heads.predictor.axis, heads.predictor.rotated, heads.predictor.heading):
        if layer is not None:  # larger weights than the initial ones: codes of size ~1
            nn.init.normal_(layer.weight, std=0.3)
    features = torch.randn(2, 8, 10, 10)
    with torch.no_grad():
        out = heads(features, RoIBatch(ROIS, PER_IMAGE))
        maps = heads.predictor(heads.conv5(features))  # (2, 9 F, 10, 10)
    f = 4 + 3 * 4 + 3 * 6 + (3 * 2 if heading else 0)
    assert maps.shape == (2, 9 * f, 10, 10)
    want = reference_pool(maps.double().numpy(), ROIS.double().numpy(), PER_IMAGE, 18, 3)
    # Per bin: 4 class logits, then v (3 x 4), u (3 x 6, B1) and the heading logits (3 x 2).
    assert out.cls_logits.shape == (4, 4)
    np.testing.assert_allclose(out.cls_logits.numpy(), want[:, :4], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        out.axis_deltas.numpy(), want[:, 4:16].reshape(4, 3, 4), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(
        out.rotated_deltas.numpy(), want[:, 16:34].reshape(4, 3, 6), rtol=1e-5, atol=1e-5
    )
    if heading:
        assert out.heading_logits is not None
        np.testing.assert_allclose(
            out.heading_logits.numpy(), want[:, 34:].reshape(4, 3, 2), rtol=1e-5, atol=1e-5
        )
    else:
        assert out.heading_logits is None


def test_rotated_codes_through_the_maps_decode_to_the_boxes() -> None:
    # Maps that are constant over the map hold the same code in every bin, so the pooled code
    # is that code: set u (B1) of each class to the code of its box against its RoI.
    gt = FrameTargets(
        torch.tensor([[6.0, 2.0, 3.9, 1.6, 0.6], [15.0, -4.0, 0.8, 0.6, -1.2]]),
        torch.tensor([0, 1]),
    )
    heads = rfcn_heads(heading=False, crop=6, bins=3).eval()
    rois = gt.hulls + torch.tensor([[0.2, -0.1, 0.3, 0.1], [-0.05, 0.0, 0.1, -0.05]])
    codes = heads.rotated_coder.encode(gt.boxes, rois)  # (2, 6)
    p = heads.predictor
    with torch.no_grad():
        for layer in (p.cls, p.axis, p.rotated):
            layer.weight.zero_()
            layer.bias.zero_()  # type: ignore[union-attr]
        cls_bias = p.cls.bias.view(9, 4)  # type: ignore[union-attr]
        rot_bias = p.rotated.bias.view(9, 3, 6)  # type: ignore[union-attr]
        rot_bias[:] = 0.0
        # The maps are shared by every RoI: cars and pedestrians score alike everywhere, and
        # class c codes box c, so RoI c decoded as class c must give box c back.
        cls_bias[:, 1:3] = 10.0
        rot_bias[:, 0] = codes[0]
        rot_bias[:, 1] = codes[1]
        out = heads(torch.randn(1, 8, 10, 10), RoIBatch(rois, (2,)))
    torch.testing.assert_close(out.rotated_deltas[0, 0], codes[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.rotated_deltas[1, 1], codes[1], atol=1e-5, rtol=1e-5)
    post = Postprocessor(
        heads.axis_coder,
        heads.rotated_coder,
        (0.3, 0.3, 0.3),
        'rotated',
        0.5,
        100,
        (1.5, 1.7, 1.7),
    )
    dets = post(out, RoIBatch(rois, (2,)))[0]
    bev = dets.bev()
    for k in range(2):
        want = gt.boxes[k].double().numpy()
        near = np.linalg.norm(bev[:, :2] - want[:2], axis=1) < 1e-3
        match = bev[near & (dets.label == k)]
        assert len(match) == 1
        np.testing.assert_allclose(match[0, 2:4], want[2:4], atol=1e-4)
        folded = box_ops.fold_yaw(torch.tensor(want[4])).item()
        assert match[0, 4] == pytest.approx(folded, abs=1e-4)


def test_loss_trains_the_position_sensitive_maps() -> None:
    torch.manual_seed(0)
    heads = rfcn_heads(heading=True).train()
    gt = FrameTargets(
        torch.tensor([[6.0, 2.0, 3.9, 1.6, 2.6], [15.0, -4.0, 0.8, 0.6, -1.2]]),
        torch.tensor([0, 1]),
    )
    proposals = torch.cat([gt.hulls + 0.1 * torch.randn(2, 4) for _ in range(4)])
    batch = heads.select([proposals], [gt])
    losses = heads.loss(heads(torch.randn(1, 8, 10, 10), batch), batch)
    total = losses.classification + losses.axis_box + losses.rotated_box + losses.heading
    assert bool(torch.isfinite(total)) and losses.rotated_box.item() > 0
    total.backward()
    for layer in (
        cast(nn.Conv2d, heads.conv5),  # rfcn_heads's stand-in for conv5
        heads.predictor.reduce,
        heads.predictor.cls,
        heads.predictor.rotated,
        heads.predictor.heading,
    ):
        assert layer is not None and layer.weight.grad is not None
        assert layer.weight.grad.abs().sum() > 0

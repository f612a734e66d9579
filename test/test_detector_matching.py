"""Target assignment (matcher with forced matches) and balanced sampling."""

from __future__ import annotations

import math

import pytest
import torch

from topnet_ros import boxes as box_ops
from topnet_ros.config import GridSpec
from topnet_ros.detector.anchors import AnchorGenerator
from topnet_ros.detector.box_coder import AxisAlignedCoder
from topnet_ros.detector.matcher import BELOW_NEGATIVE, BETWEEN_THRESHOLDS, Matcher
from topnet_ros.detector.rpn import RegionProposalNetwork, RPNHead, RPNOutput
from topnet_ros.detector.sampler import BalancedSampler
from topnet_ros.detector.targets import FrameTargets
from topnet_ros.errors import ConfigError

PAPER_ANCHORS = AnchorGenerator((1.75, 2.5, 9.0, 22.0), (1.0, 2.0, 0.5), 16, GridSpec())


def test_thresholds_and_sentinels() -> None:
    iou = torch.tensor(
        [[0.80, 0.50, 0.10, 0.00, 0.69],
         [0.20, 0.72, 0.29, 0.00, 0.30]]
    )  # fmt: skip
    matches = Matcher(0.7, 0.3, force_match=False)(iou)
    # 0.8 -> box 0; 0.72 -> box 1; 0.29 < 0.3 -> negative; 0 -> negative; 0.69 -> ignored.
    assert matches.tolist() == [0, 1, BELOW_NEGATIVE, BELOW_NEGATIVE, BETWEEN_THRESHOLDS]


def test_force_match_gives_a_weak_box_its_best_candidate() -> None:
    iou = torch.tensor([[0.9, 0.0, 0.0], [0.0, 0.2, 0.1]])
    assert Matcher(0.7, 0.3, force_match=False)(iou).tolist() == [0, -1, -1]
    assert Matcher(0.7, 0.3, force_match=True)(iou).tolist() == [0, 1, -1]


def test_force_match_skips_boxes_that_overlap_nothing() -> None:
    iou = torch.tensor([[0.0, 0.0, 0.0]])
    assert Matcher(0.7, 0.3, force_match=True)(iou).tolist() == [-1, -1, -1]


def test_no_ground_truth_makes_every_candidate_negative() -> None:
    matches = Matcher(0.7, 0.3, force_match=True)(torch.zeros((0, 5)))
    assert matches.tolist() == [BELOW_NEGATIVE] * 5


def test_bad_thresholds_are_refused() -> None:
    with pytest.raises(ConfigError):
        Matcher(0.3, 0.7, force_match=True)


def pedestrian_at_anchor_centre() -> FrameTargets:
    # Centre of feature cell (4, 12) at 0.15 m x 16: x = 4.5 * 2.4, y = -30 + 12.5 * 2.4.
    return FrameTargets(torch.tensor([[10.8, 0.0, 0.8, 0.6, 0.0]]), torch.tensor([1]))


def test_pedestrian_best_anchor_iou_is_below_the_negative_threshold() -> None:
    iou = box_ops.box_iou(pedestrian_at_anchor_centre().hulls, PAPER_ANCHORS.anchors())
    # The 0.8 x 0.6 m box lies inside the 1.75 m anchors of its cell (all three ratios have
    # the same area): IoU = 0.48 / 1.75^2 = 0.1567.
    assert iou.max().item() == pytest.approx(0.48 / 1.75**2, rel=1e-5)
    assert (Matcher(0.7, 0.3, force_match=False)(iou) >= 0).sum() == 0


def test_forced_match_gives_the_pedestrian_a_positive() -> None:
    iou = box_ops.box_iou(pedestrian_at_anchor_centre().hulls, PAPER_ANCHORS.anchors())
    matches = Matcher(0.7, 0.3, force_match=True)(iou)
    positives = (matches >= 0).nonzero().squeeze(1)
    assert positives.numel() == 1
    k = positives.item()
    assert iou[0, k].item() == pytest.approx(iou.max().item())
    # The positive is one of the 1.75 m anchors of feature cell (4, 12).
    assert k // 12 == 4 * 25 + 12 and k % 12 < 3


def test_rpn_loss_trains_the_pedestrian_anchor() -> None:
    # An RPN whose predictions are all zero: the box loss is only non-zero through the
    # forced positive, so it equals the smooth L1 of that anchor's code.
    rpn = RegionProposalNetwork(
        RPNHead(8, 8, 12), PAPER_ANCHORS, GridSpec(), Matcher(0.7, 0.3, True),
        BalancedSampler(256, 0.5), AxisAlignedCoder(), (100, 100), (10, 10), 0.7, 0.0,
    )  # fmt: skip
    n = len(PAPER_ANCHORS)
    out = RPNOutput(torch.zeros(1, n), torch.zeros(1, n, 4), PAPER_ANCHORS.anchors())
    target = pedestrian_at_anchor_centre()
    losses = rpn.loss(out, [target])
    # The positive anchor is centred on the box: codes [0, 0, 5 log(0.8 / ex), 5 log(0.6 / ey)]
    # with ex, ey its extents; smooth L1 beyond 1 is |t| - 0.5.
    iou = box_ops.box_iou(target.hulls, PAPER_ANCHORS.anchors())
    k = int(Matcher(0.7, 0.3, True)(iou).argmax())
    ratio = (1.0, 2.0, 0.5)[k % 3]
    ex, ey = 1.75 * math.sqrt(ratio), 1.75 / math.sqrt(ratio)
    expected = sum(abs(5 * math.log(size / ext)) - 0.5 for size, ext in ((0.8, ex), (0.6, ey)))
    # 1 positive + 255 negatives sampled; objectness BCE of logit 0 is log 2 for each.
    assert losses.box.item() == pytest.approx(expected / 256, rel=1e-5)
    assert losses.objectness.item() == pytest.approx(math.log(2.0), rel=1e-6)


def masks(n_pos: int, n_neg: int, n_ignored: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    labels = torch.cat([torch.ones(n_pos), torch.zeros(n_neg), torch.full((n_ignored,), -1.0)])
    perm = torch.randperm(labels.numel(), generator=torch.Generator().manual_seed(3))
    labels = labels[perm]
    return labels == 1, labels == 0


@pytest.mark.parametrize(
    ('n_pos', 'n_neg', 'want_pos', 'want_neg'),
    [(10, 1000, 10, 246), (300, 1000, 128, 128), (0, 1000, 0, 256), (200, 50, 128, 50)],
)
def test_sampler_counts(n_pos: int, n_neg: int, want_pos: int, want_neg: int) -> None:
    positive, negative = masks(n_pos, n_neg, n_ignored=40)
    pos, neg = BalancedSampler(256, 0.5)(positive, negative)
    assert (pos.numel(), neg.numel()) == (want_pos, want_neg)
    assert bool(positive[pos].all()) and bool(negative[neg].all())
    assert len(set(pos.tolist())) == pos.numel() and len(set(neg.tolist())) == neg.numel()


def test_sampler_quarter_positives_for_the_second_stage() -> None:
    positive, negative = masks(100, 100)
    pos, neg = BalancedSampler(64, 0.25)(positive, negative)
    assert (pos.numel(), neg.numel()) == (16, 48)


def test_sampler_is_random_and_reproducible() -> None:
    positive, negative = masks(500, 500)
    sampler = BalancedSampler(256, 0.5)
    a = sampler(positive, negative, torch.Generator().manual_seed(1))
    b = sampler(positive, negative, torch.Generator().manual_seed(1))
    c = sampler(positive, negative, torch.Generator().manual_seed(2))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0].sort().values, c[0].sort().values)

"""Target assignment (matcher with forced matches) and balanced sampling."""

from __future__ import annotations

import math

import pytest
import torch

from topnet_ros.config import DetectorConfig, GridSpec, ModelConfig, model_preset
from topnet_ros.detector import box_ops
from topnet_ros.detector.anchors import AnchorGenerator
from topnet_ros.detector.box_coder import AxisAlignedCoder
from topnet_ros.detector.matcher import BELOW_NEGATIVE, BETWEEN_THRESHOLDS, Matcher
from topnet_ros.detector.rpn import RegionProposalNetwork, RPNHead, RPNOutput
from topnet_ros.detector.sampler import BalancedSampler
from topnet_ros.detector.targets import FrameTargets
from topnet_ros.errors import ConfigError

PAPER_ANCHORS = AnchorGenerator((1.75, 2.5, 9.0, 22.0), (1.0, 2.0, 0.5), 16, GridSpec())


def test_thresholds_and_sentinels() -> None:
    iou = torch.tensor([[0.80, 0.50, 0.10, 0.00, 0.69], [0.20, 0.72, 0.29, 0.00, 0.30]])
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
    k = int(positives.item())  # the anchor index
    assert iou[0, k].item() == pytest.approx(iou.max().item())
    # The positive is one of the 1.75 m anchors of feature cell (4, 12).
    assert k // 12 == 4 * 25 + 12 and k % 12 < 3


def test_rpn_loss_trains_the_pedestrian_anchor() -> None:
    # An RPN whose predictions are all zero: the box loss is only non-zero through the
    # forced positive, so it equals the smooth L1 of that anchor's code.
    rpn = RegionProposalNetwork(
        RPNHead(8, 8, 12),
        PAPER_ANCHORS,
        GridSpec(),
        Matcher(0.7, 0.3, True),
        BalancedSampler(256, 0.5),
        AxisAlignedCoder(),
        (100, 100),
        (10, 10),
        0.7,
        0.0,
    )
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


# The `default` preset's anchors: stride 8 at 0.15 m, so feature cell centres lie 1.2 m apart
# at x = (r + 0.5) 1.2 and y = -30 + (c + 0.5) 1.2.
DEFAULT_ANCHORS = AnchorGenerator((1.0, 1.75, 2.5, 4.5), (1.0, 2.0, 0.5), 8, GridSpec())
PEDESTRIAN = 1


def default_matcher(top_k: int = 4) -> Matcher:
    return Matcher(0.7, 0.3, force_match=True, top_k=top_k, top_k_min_iou=0.1)


def pedestrian(x: float, y: float) -> FrameTargets:
    return FrameTargets(torch.tensor([[x, y, 0.8, 0.6, 0.0]]), torch.tensor([PEDESTRIAN]))


def counts(matches: torch.Tensor) -> tuple[int, int]:
    """(positives, ignored) of a single-box match vector."""
    return int((matches == 0).sum()), int((matches == BETWEEN_THRESHOLDS).sum())


def test_pedestrian_between_two_anchor_centres_gets_its_four_best_anchors() -> None:
    # Hull x [5.6, 6.4], y [0.3, 0.9], halfway between the centres (5.4, 0.6) and (6.6, 0.6).
    # By hand, the same for both centres: size 1 ratio 2 (1.4142 x 0.7071 m) overlaps it by
    # 0.5071 x 0.6 = 0.3043 m^2, IoU 0.3043 / (1 + 0.48 - 0.3043) = 0.2588; size 1.75 ratio 2
    # (2.4749 x 1.2374) holds it whole, IoU 0.48 / 3.0625 = 0.1567; next, size 1 ratio 1:
    # 0.3 x 0.6 = 0.18 m^2, IoU 0.18 / 1.30 = 0.1385.
    target = pedestrian(6.0, 0.6)
    iou = box_ops.box_iou(target.hulls, DEFAULT_ANCHORS.anchors())
    top = iou[0].topk(6).values
    torch.testing.assert_close(
        top, torch.tensor([0.2588, 0.2588, 0.1567, 0.1567, 0.1385, 0.1385]), atol=2e-4, rtol=0
    )
    # The paper's rule: one of the two equally good anchors is positive, the other negative.
    old = Matcher(0.7, 0.3, force_match=True)(iou)
    assert counts(old) == (1, 0)
    twin = iou[0].topk(2).indices
    assert sorted(old[twin].tolist()) == [BELOW_NEGATIVE, 0]
    # Top 4: both 0.2588 anchors and both 0.1567 anchors; the 0.1385 ones stay negatives.
    new = default_matcher()(iou)
    assert counts(new) == (4, 0)
    assert set((new == 0).nonzero().squeeze(1).tolist()) == set(iou[0].topk(4).indices.tolist())
    # Per class, the pedestrian's negative threshold 0.15 spares nothing more here: the next
    # anchors (0.1385) lie below it.
    assert counts(default_matcher()(iou, torch.tensor([0.15]))) == (4, 0)


def test_pedestrian_at_an_anchor_centre_gains_an_ignore_band() -> None:
    # Hull x [5.0, 5.8], y [0.3, 0.9] centred on (5.4, 0.6). Size 1, ratios 1 and 2 hold it
    # whole: IoU 0.48; ratio 1/2 (0.7071 x 1.4142): 0.4243 / 1.0557 = 0.4019; the three
    # 1.75 m anchors hold it whole: 0.48 / 3.0625 = 0.1567 each.
    target = pedestrian(5.4, 0.6)
    iou = box_ops.box_iou(target.hulls, DEFAULT_ANCHORS.anchors())
    top = iou[0].topk(6).values
    torch.testing.assert_close(
        top, torch.tensor([0.48, 0.48, 0.4019, 0.1567, 0.1567, 0.1567]), atol=2e-4, rtol=0
    )
    # Paper rule: 1 forced positive, the other 0.48 and the 0.40 ignored, 1.75 m ones negative.
    assert counts(Matcher(0.7, 0.3, force_match=True)(iou)) == (1, 2)
    # Top 4 (0.48, 0.48, 0.40 and one 0.1567) positive; the other two 1.75 m anchors fall in
    # the pedestrian's ignore band [0.15, 0.7) and are no longer negatives.
    new = default_matcher()(iou, torch.tensor([0.15]))
    assert counts(new) == (4, 2)
    assert counts(default_matcher()(iou)) == (4, 0)
    # Every other anchor is a negative: those overlapping the box have IoU < 0.15.
    assert bool((iou[0][new == BELOW_NEGATIVE] < 0.15).all())


def test_top_k_respects_the_floor_and_never_steals() -> None:
    iou = torch.tensor([[0.90, 0.40, 0.05, 0.00, 0.30], [0.00, 0.35, 0.20, 0.12, 0.00]])
    matches = Matcher(0.7, 0.3, force_match=True, top_k=3, top_k_min_iou=0.1)(iou)
    # Box 0 claims 0.40 and 0.30 besides its 0.90; box 1 claims 0.35 (its best, forced), 0.20
    # and 0.12. Candidate 1 is claimed by both: it is box 1's best, so box 1 keeps it.
    assert matches.tolist() == [0, 1, 1, 1, 0]
    # Box 1's runners-up are below a floor of 0.25: only its forced best is claimed.
    matches = Matcher(0.7, 0.3, force_match=True, top_k=3, top_k_min_iou=0.25)(iou)
    assert matches.tolist() == [0, 1, BELOW_NEGATIVE, BELOW_NEGATIVE, 0]


def test_top_k_gives_a_shared_runner_up_to_the_box_it_overlaps_most() -> None:
    iou = torch.tensor([[0.50, 0.30, 0.00], [0.00, 0.25, 0.60]])
    matches = Matcher(0.7, 0.3, force_match=True, top_k=2, top_k_min_iou=0.1)(iou)
    assert matches.tolist() == [0, 0, 1]


def test_top_k_does_not_take_a_threshold_positive() -> None:
    iou = torch.tensor([[0.80, 0.75, 0.00], [0.00, 0.72, 0.74]])
    matches = Matcher(0.7, 0.3, force_match=True, top_k=3, top_k_min_iou=0.05)(iou)
    # Candidate 1 is box 0's by threshold (0.75 > 0.72) and box 1's runner-up: it stays box 0's.
    assert matches.tolist() == [0, 0, 1]


def test_per_box_negative_thresholds() -> None:
    iou = torch.tensor([[0.20, 0.00, 0.10], [0.00, 0.20, 0.12]])
    matcher = Matcher(0.7, 0.3, force_match=False)
    assert matcher(iou).tolist() == [BELOW_NEGATIVE] * 3
    # Box 1 (small) ignores from 0.1: candidates 1 and 2 overlap it that much; candidate 2
    # overlaps box 0 by 0.10 only, which is below box 0's 0.3, but box 1 spares it.
    got = matcher(iou, torch.tensor([0.3, 0.1]))
    assert got.tolist() == [BELOW_NEGATIVE, BETWEEN_THRESHOLDS, BETWEEN_THRESHOLDS]
    with pytest.raises(ValueError):
        matcher(iou, torch.tensor([0.3]))


def test_rpn_match_widens_the_band_around_small_boxes_only() -> None:
    rpn = RegionProposalNetwork(
        RPNHead(8, 8, 12),
        DEFAULT_ANCHORS,
        GridSpec(),
        default_matcher(),
        BalancedSampler(256, 0.5),
        AxisAlignedCoder(),
        (100, 100),
        (10, 10),
        0.7,
        0.0,
        small_box=(2.0, 0.15),
    )
    target = pedestrian(5.4, 0.6)  # 0.8 x 0.6 = 0.48 m^2 < 2 m^2
    iou = box_ops.box_iou(target.hulls, DEFAULT_ANCHORS.anchors())
    assert counts(rpn.match(iou, target.boxes)) == (4, 2)
    # The same hull with a footprint of 2 m^2 or more counts as large: no band (0.3 applies).
    large = target.boxes.clone()
    large[:, 2:4] = torch.tensor([2.0, 1.0])
    assert counts(rpn.match(iou, large)) == (4, 0)


def test_bad_top_k_is_refused() -> None:
    with pytest.raises(ConfigError):
        Matcher(0.7, 0.3, force_match=True, top_k=0)
    with pytest.raises(ConfigError):
        Matcher(0.7, 0.3, force_match=True, top_k=2, top_k_min_iou=1.5)


def test_paper_presets_keep_the_single_forced_match() -> None:
    for name in ('net1', 'net2', 'net3', 'net4', 'net5', 'net6', 'net7', 'net8'):
        det = model_preset(name).detector
        assert (det.rpn_force_match_top_k, det.rpn_small_box_m2) == (1, 0.0)
    # A model file written before these fields existed reads back with the paper's rule.
    data = model_preset('default').to_dict()
    new = (
        'rpn_force_match_top_k',
        'rpn_force_match_min_iou',
        'rpn_small_box_m2',
        'rpn_small_box_negative_iou',
    )
    for key in new:
        del data['detector'][key]
    old = ModelConfig.from_dict(data)
    assert (old.detector.rpn_force_match_top_k, old.detector.rpn_small_box_m2) == (1, 0.0)
    assert old.detector.anchor_sizes_m == model_preset('default').detector.anchor_sizes_m


def test_bad_small_box_settings_are_refused() -> None:
    with pytest.raises(ConfigError, match='rpn_small_box_negative_iou'):
        DetectorConfig(rpn_small_box_negative_iou=0.8)
    with pytest.raises(ConfigError, match='rpn_small_box_m2'):
        DetectorConfig(rpn_small_box_m2=-1.0)
    with pytest.raises(ConfigError, match='rpn_force_match_top_k'):
        DetectorConfig(rpn_force_match_top_k=0)

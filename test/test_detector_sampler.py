"""Second-stage sampling balanced over objects: rare objects are always drawn."""

from __future__ import annotations

import torch

from topnet_ros.detector.sampler import BalancedSampler, _round_robin


def test_round_robin_keys_take_one_per_object_per_round() -> None:
    objects = torch.tensor([5, 5, 2, 5, 7, 2])  # a random order of six candidates
    order = torch.argsort(_round_robin(objects))
    rounds = objects[order].tolist()
    # Round one: the first candidate of each object in the given order (5, 2, 7), then round
    # two (5, 2), then the last 5.
    assert rounds == [5, 2, 7, 5, 2, 5]
    assert order.tolist() == [0, 2, 4, 1, 5, 3]


def test_every_object_is_drawn_when_positives_are_few() -> None:
    # 30 positives on a car (object 0), one each on a pedestrian (1) and a cyclist (2); room
    # for 4 positives in the batch.
    objects = torch.tensor([0] * 30 + [1, 2] + [-1] * 40)
    positive = objects >= 0
    negative = ~positive
    sampler = BalancedSampler(8, 0.5, balance_objects=True)
    for seed in range(20):
        pos, neg = sampler(positive, negative, torch.Generator().manual_seed(seed), objects)
        assert len(pos) == 4 and len(neg) == 4
        assert set(objects[pos].tolist()) == {0, 1, 2}
        assert positive[pos].all() and negative[neg].all()


def test_without_balancing_the_draw_is_the_plain_random_one() -> None:
    objects = torch.tensor([0] * 30 + [1, 2] + [-1] * 40)
    positive = objects >= 0
    plain = BalancedSampler(8, 0.5)
    balanced_off = BalancedSampler(8, 0.5, balance_objects=False)
    a = plain(positive, ~positive, torch.Generator().manual_seed(3))
    b = balanced_off(positive, ~positive, torch.Generator().manual_seed(3), objects)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    missed = sum(
        not {1, 2}
        <= set(objects[plain(positive, ~positive, torch.Generator().manual_seed(s))[0]].tolist())
        for s in range(20)
    )
    assert missed > 10  # the rare objects are usually left out without balancing

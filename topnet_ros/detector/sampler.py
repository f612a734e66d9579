"""Balanced sampling of positive and negative candidates for a loss.

At most ``batch_size * positive_fraction`` positives are drawn at random; negatives fill the
rest of the batch (so an image without objects trains on ``batch_size`` negatives), as in the
TF Object Detection API's balanced sampler. Draws use torch's global generator unless one is
given, so a training run that saves torch's RNG state resumes with the same draws.

With ``balance_objects``, positives are drawn round-robin over the objects they match (one
per object, then a second per object, ...), so that a frame's few pedestrians are not crowded
out of the batch by the many proposals around its cars.
"""

from __future__ import annotations

import torch
from torch import Tensor

from topnet_ros.errors import ConfigError


class BalancedSampler:
    """Draws a batch of positives and negatives from match labels.

    Args:
        batch_size: candidates per image in the loss.
        positive_fraction: the largest share of positives in the batch.
    """

    def __init__(
        self, batch_size: int, positive_fraction: float, balance_objects: bool = False
    ) -> None:
        if batch_size < 1 or not 0.0 < positive_fraction <= 1.0:
            raise ConfigError(
                f'sampler: need batch_size >= 1 and 0 < positive_fraction <= 1, '
                f'got {batch_size} and {positive_fraction}'
            )
        self.batch_size = batch_size
        self.positive_fraction = positive_fraction
        self.balance_objects = balance_objects

    def __call__(
        self,
        positive: Tensor,
        negative: Tensor,
        generator: torch.Generator | None = None,
        objects: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Sample indices.

        Args:
            positive: (N,) bool, candidates that may be drawn as positives.
            negative: (N,) bool, candidates that may be drawn as negatives.
            generator: a CPU generator; torch's global one when None.
            objects: (N,) int64, the object each candidate matches (read at the positives);
                used with ``balance_objects``.

        Returns:
            (P,) and (Q,) int64 indices of the drawn positives and negatives, P + Q <=
            batch_size, P <= batch_size * positive_fraction.
        """
        pos = positive.nonzero().squeeze(1)
        neg = negative.nonzero().squeeze(1)
        num_pos = min(pos.numel(), int(self.batch_size * self.positive_fraction))
        num_neg = min(neg.numel(), self.batch_size - num_pos)
        pick_pos = torch.randperm(pos.numel(), generator=generator).to(pos.device)
        if self.balance_objects and objects is not None and pos.numel():
            pick_pos = pick_pos[torch.argsort(_round_robin(objects[pos][pick_pos]))]
        pick_pos = pick_pos[:num_pos]
        pick_neg = torch.randperm(neg.numel(), generator=generator)[:num_neg].to(neg.device)
        return pos[pick_pos], neg[pick_neg]


def _round_robin(objects: Tensor) -> Tensor:
    """For candidates in a random order, a sort key that takes one per object per round.

    Args:
        objects: (P,) int64 object of each candidate, candidates in random order.

    Returns:
        (P,) int64 keys: ``rank within its object * P + position``, so sorting by the key
        gives every object's first candidate, then every object's second, ... and, within a
        round, the random order.
    """
    p = objects.numel()
    order = torch.argsort(objects, stable=True)  # candidates grouped by object, random within
    grouped = objects[order]
    index = torch.arange(p, device=objects.device)
    starts = torch.ones(p, dtype=torch.bool, device=objects.device)
    starts[1:] = grouped[1:] != grouped[:-1]
    first = torch.cummax(torch.where(starts, index, torch.zeros_like(index)), 0).values
    rank = torch.empty_like(index)
    rank[order] = index - first
    return rank * p + index

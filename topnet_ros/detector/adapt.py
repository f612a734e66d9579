"""Adapting a trained detector to another sensor without labels: batch-norm statistics.

A network trained on one sensor's scans normalises its features with that sensor's running
means and variances. Re-estimating them on unlabelled scans of the target sensor (AdaBN, Li et
al. 2016) adapts it at the cost of one forward pass per scan: no weight changes, no labels.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from topnet_ros.errors import DataError

_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d)


def batch_norms(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """The model's batch-norm layers (frozen batch norm, a plain buffer, is not one)."""
    return [m for m in model.modules() if isinstance(m, _NORMS)]


@torch.no_grad()
def reestimate_batch_norm(model: nn.Module, images: Iterable[torch.Tensor]) -> int:
    """Replace every batch-norm layer's running mean and variance by their plain average
    over ``images`` (each (1, C, rows, cols) or (C, rows, cols)), in place.

    Only the layers the images reach are changed: the backbone for a backbone-only pass. The
    model is left in eval mode.

    Args:
        model: the network, or the part of it whose layers are to adapt (e.g. its backbone).
        images: the normalised grid maps of unlabelled target scans.

    Returns:
        The number of images used.

    Raises:
        DataError: the model has no batch-norm layer, or no image came.
    """
    norms = batch_norms(model)
    if not norms:
        raise DataError('the model has no batch-norm layers to adapt (frozen or group norm)')
    saved = []
    for m in norms:
        if m.running_mean is None or m.running_var is None:
            raise DataError('a batch-norm layer without running statistics cannot be adapted')
        saved.append((m.momentum, m.running_mean.clone(), m.running_var.clone()))
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average over every batch
    model.eval()
    for m in norms:
        m.train()
    count = 0
    try:
        for image in images:
            batch = image if image.dim() == 4 else image[None]
            model(batch)
            count += int(batch.shape[0])
    finally:
        model.eval()
        for m, (momentum, mean, var) in zip(norms, saved, strict=True):
            m.momentum = momentum
            if count == 0 and m.running_mean is not None and m.running_var is not None:
                m.running_mean.copy_(mean)
                m.running_var.copy_(var)
    if count == 0:
        raise DataError('no scans to re-estimate the batch-norm statistics on')
    return count

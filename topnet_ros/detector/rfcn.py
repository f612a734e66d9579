"""R-FCN's second stage (Dai et al. 2016) as the TF Object Detection API builds it.

ResNet conv5 runs once on the whole stride-16 feature map (stride 1, no dilation: the API's
``_extract_box_classifier_features`` of its Faster R-CNN ResNets, which R-FCN calls on the map
instead of on crops). A 1 x 1 convolution with ReLU reduces it to ``depth`` channels (1024,
the API's ``reduce_depth``), and 1 x 1 convolutions without activation make k x k groups of
position-sensitive maps: the class logits (K + 1) and, per class, the paper's axis-aligned
code v (4), its rotated code u (D: 6 for B1) and, with the heading classifier, its two
heading logits. Position-sensitive RoI pooling reads bin (i, j) of each RoI from group
i k + j only, averages the bin's samples, and the k x k bins vote by averaging: one vector
per RoI and no layer that runs per RoI, which is what makes R-FCN fast.

Where this follows the API and where not:

- Like its sample config: 3 x 3 bins, 18 x 18 samples per RoI (6 x 6 a bin), depth 1024,
  per-class box codes (not shared across classes), average pooling then voting
  (``global_pool``).
- The channel groups are laid out as the API's ``tf.split`` leaves them: group g = i k + j
  holds channels [g C, (g + 1) C), bin row i first. Rows run along +x (forward) and columns
  along +y in these grid maps, so i counts along x.
- Samples sit at the centres of the bin's 6 x 6 parts (``RoICrop``'s geometry, which the
  Faster R-CNN crops use too), not at ``crop_and_resize``'s corner-aligned positions: a
  feature cell's value stands for its centre in this package's anchors and crops.
- The heading logits are maps of their own beside the API's two (classes, locations), and
  the box codes are split into v and u maps; a 1 x 1 convolution per kind is the same as one
  with their channels stacked, and keeps BoxPredictor's initialisation per kind.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from topnet_ros.config import GridSpec
from topnet_ros.detector.roi_heads import (
    RoIBatch,
    RoICrop,
    RoIHeadOutput,
    RoITraining,
    SecondStage,
)
from topnet_ros.errors import ConfigError


class PSRoIPool(RoICrop):
    """Position-sensitive crop-and-resize with average pooling and voting.

    Each RoI's ``crop_size`` x ``crop_size`` samples (RoICrop's lattice: bilinear, zeros
    outside the map) are split into ``bins`` x ``bins`` bins of m x m, m = crop_size / bins.
    Bin (i, j), i along rows (+x) and j along columns (+y), reads channel group i bins + j of
    the maps; its samples are averaged, then the bins.

    (B, bins^2 C, H, W) maps, (R, 4) RoIs -> (R, C) float32.
    """

    def __init__(
        self,
        spec: GridSpec,
        stride: int,
        crop_size: int = 18,
        bins: int = 3,
        min_extent_m: float = 0.0,
    ) -> None:
        super().__init__(spec, stride, crop_size, min_extent_m)
        if bins < 1 or crop_size % bins:
            raise ConfigError(
                f'position-sensitive pooling: crop_size {crop_size} must be a '
                f'multiple of the bins ({bins})'
            )
        self.bins = bins

    def forward(self, features: Tensor, rois: Tensor, per_image: tuple[int, ...]) -> Tensor:
        """(B, bins^2 C, H, W) maps, (R, 4) RoIs -> (R, C) float32."""
        _, depth, rows, cols = features.shape
        k, m = self.bins, self.crop_size // self.bins
        if depth % (k * k):
            raise ValueError(
                f'position-sensitive pooling: {depth} channels are not {k * k} groups'
            )
        channels = depth // (k * k)
        grid = self.lattice(rois, rows, cols)  # (R, n, n, 2), n = k m
        # (R, k, m, k, m, 2) -> (k, k, R, m, m, 2): the bins become grid_sample's batch, each
        # sampling its own channel group.
        grid = grid.view(-1, k, m, k, m, 2).permute(1, 3, 0, 2, 4, 5)
        pooled = []
        start = 0
        for b, count in enumerate(per_image):
            if count == 0:
                continue
            part = grid[:, :, start : start + count].reshape(k * k, count * m, m, 2)
            start += count
            groups = features[b].float().view(k * k, channels, rows, cols)
            # (k^2, C, count m, m)
            out = F.grid_sample(
                groups, part, mode='bilinear', padding_mode='zeros', align_corners=False
            )
            # The mean of all k^2 m^2 samples is the mean of the bin means (equal bins): the
            # average pooling and the vote at once.
            pooled.append(out.view(k * k, channels, count, m * m).mean(dim=(0, 3)).t())
        if not pooled:
            return features.new_zeros((0, channels), dtype=torch.float32)
        return torch.cat(pooled)  # (R, C)


class PSPredictor(nn.Module):
    """Depth reduction and the position-sensitive maps of classes, v, u and headings.

    Args:
        in_channels: channels of the conv5 map.
        depth: channels after the 1 x 1 reduction (1024 in the API).
        bins: k, bins per side.
        num_classes: K.
        rotated_code_size: D.
        heading: whether to predict the two heading logits per class.
    """

    def __init__(
        self,
        in_channels: int,
        depth: int,
        bins: int,
        num_classes: int,
        rotated_code_size: int,
        heading: bool,
    ) -> None:
        super().__init__()
        self.bins = bins
        self.num_classes = num_classes
        self.rotated_code_size = rotated_code_size
        groups = bins * bins
        self.reduce = nn.Conv2d(in_channels, depth, 1)
        self.cls = nn.Conv2d(depth, groups * (num_classes + 1), 1)
        self.axis = nn.Conv2d(depth, groups * num_classes * 4, 1)
        self.rotated = nn.Conv2d(depth, groups * num_classes * rotated_code_size, 1)
        self.heading = nn.Conv2d(depth, groups * num_classes * 2, 1) if heading else None
        nn.init.kaiming_normal_(self.reduce.weight, mode='fan_out', nonlinearity='relu')
        nn.init.zeros_(self.reduce.bias)  # type: ignore[arg-type]
        # BoxPredictor's initialisation: a pooled output is a mean of these layers' outputs.
        for layer, std in (
            (self.cls, 0.01),
            (self.axis, 0.001),
            (self.rotated, 0.001),
            (self.heading, 0.01),
        ):
            if layer is not None:
                nn.init.normal_(layer.weight, std=std)
                nn.init.zeros_(layer.bias)  # type: ignore[arg-type]

    def sizes(self) -> tuple[int, ...]:
        """Channels per bin of each output kind: classes, v, u (and headings)."""
        k, d = self.num_classes, self.rotated_code_size
        return (k + 1, k * 4, k * d) + ((k * 2,) if self.heading is not None else ())

    def forward(self, features: Tensor) -> Tensor:
        """(B, C, H, W) conv5 features -> (B, k^2 F, H, W) maps, F = sum(sizes()).

        Channel group g (F channels) is bin g's: its classes, then v, u and headings.
        """
        x = F.relu(self.reduce(features))
        b, _, h, w = x.shape
        layers = [self.cls, self.axis, self.rotated]
        if self.heading is not None:
            layers.append(self.heading)
        groups = self.bins * self.bins
        maps = [layer(x).view(b, groups, -1, h, w) for layer in layers]
        return torch.cat(maps, dim=2).view(b, -1, h, w)

    def outputs(self, pooled: Tensor) -> RoIHeadOutput:
        """(R, F) pooled maps -> RoIHeadOutput (float32)."""
        r, k = pooled.shape[0], self.num_classes
        parts = torch.split(pooled.float(), list(self.sizes()), dim=1)
        heading = parts[3].reshape(r, k, 2) if len(parts) > 3 else None
        return RoIHeadOutput(
            parts[0],
            parts[1].reshape(r, k, 4),
            parts[2].reshape(r, k, self.rotated_code_size),
            heading,
        )


class RFCNHeads(SecondStage):
    """R-FCN's second stage: conv5 on the map, position-sensitive maps, pooling per RoI.

    Args:
        conv5: (B, C, H, W) -> (B, C5, H, W), the ResNet conv5 stage at stride 1.
        predictor: the reduction and position-sensitive maps.
        pool: the position-sensitive RoI pooling.
        training: assignment, sampling and coders (see SecondStage).
    """

    def __init__(
        self, conv5: nn.Module, predictor: PSPredictor, pool: PSRoIPool, training: RoITraining
    ) -> None:
        super().__init__(training)
        if pool.bins != predictor.bins:
            raise ConfigError(f'R-FCN: {predictor.bins} bins in the maps, {pool.bins} pooled')
        self.conv5 = conv5
        self.predictor = predictor
        self.pool = pool

    def forward(self, features: Tensor, batch: RoIBatch) -> RoIHeadOutput:
        """Predictions for every RoI of ``batch`` from (B, C, H, W) stride-16 features."""
        maps = self.predictor(self.conv5(features))  # (B, k^2 F, H, W)
        return self.predictor.outputs(self.pool(maps, batch.rois, batch.per_image))

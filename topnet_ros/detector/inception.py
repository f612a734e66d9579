"""Inception v2 (BN-Inception, Ioffe and Szegedy 2015) as the TF API's Faster R-CNN uses it.

``InceptionV2Trunk`` is the first stage, the network up to Mixed_4e: (B, C_in, H, W) ->
(B, 576, ceil(H / 16), ceil(W / 16)). ``InceptionV2Mixed5Head`` is the second-stage box head,
the Mixed_5a, 5b and 5c blocks on each 7 x 7 crop (Mixed_5a halves it to 4 x 4), then average
pooling: (R, 576, 7, 7) -> (R, 1024). That is the split of the TF Object Detection API's
``faster_rcnn_inception_v2`` feature extractor; the layer depths are the published ones
(``MIXED_BLOCKS``), times ``depth_multiplier`` with at least 16 channels, as the API's
``depth_multiplier`` and ``min_depth`` make them.

Every convolution is convolution, normalisation (``norm``: batch, frozen or group, as for the
ResNets) and ReLU. Where this departs from the API:

- The first layer is the API's separable 7 x 7 stride-2 convolution (depthwise, then 1 x 1
  to 64 channels). Its depthwise multiplier is min(8, 64 // C_in): 8 for up to 8 input
  channels, as the API's min(64 / 3, 8) for RGB, and fewer beyond, so that the depthwise part
  does not have more channels than the 64 it feeds (the API's rule for that layer) whatever
  the grid's layers.
- Padding is symmetric (PyTorch's), as in this package's ResNets: a stride-2 layer gives
  ceil(size / 2) cells as TF's 'SAME' does, and the feature cells line up with the anchors.
- Normalisation layers keep their scale (the API's arg scope drops it), as the ResNets here.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from topnet_ros.detector.backbone import init_conv_weights, norm_layer

# The TF API's min_depth: no layer narrower than this at small depth multipliers.
MIN_DEPTH = 16


class MixedSpec(NamedTuple):
    """One Inception block, in the columns of the BN-Inception paper's table.

    A block concatenates a 1 x 1 branch (``conv1``; 0: none), a 1 x 1 -> 3 x 3 branch, a
    1 x 1 -> 3 x 3 -> 3 x 3 branch and a 3 x 3 pooling branch ('avg' or 'max') with a 1 x 1
    projection (``pool_proj``; 0: the pooled input itself). With stride 2 the last 3 x 3 of
    each branch and the pooling have stride 2.
    """

    conv1: int
    reduce3: int
    conv3: int
    reduce33: int
    conv33: int
    pool: str
    pool_proj: int
    stride: int


MIXED_BLOCKS: dict[str, MixedSpec] = {
    'Mixed_3b': MixedSpec(64, 64, 64, 64, 96, 'avg', 32, 1),
    'Mixed_3c': MixedSpec(64, 64, 96, 64, 96, 'avg', 64, 1),
    'Mixed_4a': MixedSpec(0, 128, 160, 64, 96, 'max', 0, 2),
    'Mixed_4b': MixedSpec(224, 64, 96, 96, 128, 'avg', 128, 1),
    'Mixed_4c': MixedSpec(192, 96, 128, 96, 128, 'avg', 128, 1),
    'Mixed_4d': MixedSpec(160, 128, 160, 128, 160, 'avg', 96, 1),
    'Mixed_4e': MixedSpec(96, 128, 192, 160, 192, 'avg', 96, 1),
    'Mixed_5a': MixedSpec(0, 128, 192, 192, 256, 'max', 0, 2),
    'Mixed_5b': MixedSpec(352, 192, 320, 160, 224, 'avg', 128, 1),
    'Mixed_5c': MixedSpec(352, 192, 320, 192, 224, 'max', 128, 1),
}
FIRST_STAGE_BLOCKS = (
    'Mixed_3b',
    'Mixed_3c',
    'Mixed_4a',
    'Mixed_4b',
    'Mixed_4c',
    'Mixed_4d',
    'Mixed_4e',
)
BOX_HEAD_BLOCKS = ('Mixed_5a', 'Mixed_5b', 'Mixed_5c')


def scaled_depth(depth: int, multiplier: float) -> int:
    """A layer's channels at ``multiplier``: int(depth x multiplier), at least MIN_DEPTH."""
    return max(int(depth * multiplier), MIN_DEPTH)


def conv_norm_relu(cin: int, cout: int, kernel: int, stride: int, norm: str) -> nn.Sequential:
    """Convolution (no bias, 'same' padding), normalisation, ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False),
        norm_layer(norm, cout),
        nn.ReLU(inplace=True),
    )


class Mixed(nn.Module):
    """An Inception block (see MixedSpec): (N, C_in, H, W) -> (N, out_channels, H / s, W / s)."""

    def __init__(self, cin: int, spec: MixedSpec, norm: str, multiplier: float = 1.0) -> None:
        super().__init__()

        def depth(d: int) -> int:
            return scaled_depth(d, multiplier)

        s = spec.stride
        self.conv1 = conv_norm_relu(cin, depth(spec.conv1), 1, 1, norm) if spec.conv1 else None
        self.conv3 = nn.Sequential(
            conv_norm_relu(cin, depth(spec.reduce3), 1, 1, norm),
            conv_norm_relu(depth(spec.reduce3), depth(spec.conv3), 3, s, norm),
        )
        self.conv33 = nn.Sequential(
            conv_norm_relu(cin, depth(spec.reduce33), 1, 1, norm),
            conv_norm_relu(depth(spec.reduce33), depth(spec.conv33), 3, 1, norm),
            conv_norm_relu(depth(spec.conv33), depth(spec.conv33), 3, s, norm),
        )
        # TF's 'SAME' average pooling divides by the cells inside the map only.
        self.pool: nn.Module = (
            nn.MaxPool2d(3, s, 1)
            if spec.pool == 'max'
            else nn.AvgPool2d(3, s, 1, count_include_pad=False)
        )
        self.pool_proj = (
            conv_norm_relu(cin, depth(spec.pool_proj), 1, 1, norm) if spec.pool_proj else None
        )
        self.out_channels = (
            (depth(spec.conv1) if spec.conv1 else 0)
            + depth(spec.conv3)
            + depth(spec.conv33)
            + (depth(spec.pool_proj) if spec.pool_proj else cin)
        )

    def forward(self, x: Tensor) -> Tensor:
        pooled = self.pool(x)
        branches = [self.conv3(x), self.conv33(x)]
        if self.conv1 is not None:
            branches.insert(0, self.conv1(x))
        branches.append(pooled if self.pool_proj is None else self.pool_proj(pooled))
        return torch.cat(branches, dim=1)


def _blocks(
    names: tuple[str, ...], cin: int, norm: str, multiplier: float
) -> tuple[nn.Sequential, int]:
    """The blocks ``names`` in a row, and their output channels."""
    blocks = []
    for name in names:
        block = Mixed(cin, MIXED_BLOCKS[name], norm, multiplier)
        blocks.append(block)
        cin = block.out_channels
    return nn.Sequential(*blocks), cin


class InceptionV2Trunk(nn.Module):
    """Inception v2 up to Mixed_4e: (B, C_in, H, W) -> (B, 576, ceil(H / 16), ceil(W / 16)).

    Any number of input channels (the grid's layers); 576 channels at depth_multiplier 1.
    """

    stride = 16

    def __init__(self, in_channels: int, norm: str = 'batch', depth_multiplier: float = 1.0):
        super().__init__()
        d64, d192 = scaled_depth(64, depth_multiplier), scaled_depth(192, depth_multiplier)
        depthwise = in_channels * max(1, min(8, d64 // in_channels))
        self.stem = nn.Sequential(
            # Conv2d_1a_7x7, separable: depthwise 7 x 7 stride 2, then 1 x 1 (normalised).
            nn.Conv2d(in_channels, depthwise, 7, 2, 3, groups=in_channels, bias=False),
            nn.Conv2d(depthwise, d64, 1, bias=False),
            norm_layer(norm, d64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),  # MaxPool_2a_3x3
            conv_norm_relu(d64, d64, 1, 1, norm),  # Conv2d_2b_1x1
            conv_norm_relu(d64, d192, 3, 1, norm),  # Conv2d_2c_3x3
            nn.MaxPool2d(3, 2, 1),  # MaxPool_3a_3x3
        )
        self.mixed, self.out_channels = _blocks(FIRST_STAGE_BLOCKS, d192, norm, depth_multiplier)
        init_conv_weights(self)

    def forward(self, x: Tensor) -> Tensor:
        return self.mixed(self.stem(x))  # (B, 576, H / 16, W / 16)


class InceptionV2Mixed5Head(nn.Module):
    """Mixed_5a-5c on each crop, then average pooling: (R, C_in, 7, 7) -> (R, 1024)."""

    def __init__(self, in_channels: int, norm: str = 'batch', depth_multiplier: float = 1.0):
        super().__init__()
        self.mixed, self.out_channels = _blocks(
            BOX_HEAD_BLOCKS, in_channels, norm, depth_multiplier
        )
        init_conv_weights(self)

    def forward(self, crops: Tensor) -> Tensor:
        return self.mixed(crops).mean(dim=(2, 3))  # (R, 1024)

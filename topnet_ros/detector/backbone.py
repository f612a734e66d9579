"""Feature extractors on grid maps: ResNet-18/50/101 truncated at stride 16, and a light one.

Every extractor takes a (B, C, rows, cols) grid tensor with any number of input channels and
returns one feature map; its ``stride`` says how many grid cells one feature cell spans. The
ResNets are the paper's (conv1-conv4, as the TF Object Detection API cuts them); their conv5
stage is the second-stage box head (``ResNetConv5Head``), applied to each 7 x 7 crop with
stride 1 and followed by average pooling, as the TF API's Faster R-CNN ResNet does (R-FCN runs
the same stage, ``resnet_conv5``, once on the whole feature map).

Normalisation (``norm``): 'batch' is ordinary batch norm (statistics over B x H x W, which is
plenty with B = 1 on a 400 x 400 map); 'frozen' keeps fixed statistics and affine parameters
(fine-tuning with batch size 1); 'group' is GroupNorm, independent of the batch.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from topnet_ros.errors import ConfigError

NORMS = ('batch', 'frozen', 'group')


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters (buffers, never trained)."""

    weight: Tensor
    bias: Tensor
    running_mean: Tensor
    running_var: Tensor

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer('weight', torch.ones(channels))
        self.register_buffer('bias', torch.zeros(channels))
        self.register_buffer('running_mean', torch.zeros(channels))
        self.register_buffer('running_var', torch.ones(channels))

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale.view(1, -1, 1, 1).to(x.dtype) + shift.view(1, -1, 1, 1).to(x.dtype)


def group_count(channels: int, max_groups: int = 32) -> int:
    """The largest number of groups <= max_groups that divides ``channels``."""
    return next(g for g in range(min(max_groups, channels), 0, -1) if channels % g == 0)


def norm_layer(kind: str, channels: int) -> nn.Module:
    """A normalisation layer of ``kind`` ('batch', 'frozen' or 'group') for ``channels``."""
    if kind == 'batch':
        return nn.BatchNorm2d(channels)
    if kind == 'frozen':
        return FrozenBatchNorm2d(channels)
    if kind == 'group':
        return nn.GroupNorm(group_count(channels), channels)
    raise ConfigError(f'norm must be one of {NORMS}, got {kind!r}')


def _zero_last_norm(norm: nn.Module) -> None:
    # A residual branch that starts at zero makes a deep net trained from scratch start as a
    # shallow one (Goyal et al. 2017); frozen norms have no trainable weight to zero.
    if isinstance(norm, nn.BatchNorm2d | nn.GroupNorm):
        nn.init.zeros_(norm.weight)


class BasicBlock(nn.Module):
    """Two 3 x 3 convolutions with a shortcut (ResNet-18/34)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int, dilation: int, norm: str) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 3, stride, dilation, dilation, bias=False)
        self.bn1 = norm_layer(norm, width)
        self.conv2 = nn.Conv2d(width, cout, 3, 1, dilation, dilation, bias=False)
        self.bn2 = norm_layer(norm, cout)
        _zero_last_norm(self.bn2)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), norm_layer(norm, cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + self.shortcut(x))


class Bottleneck(nn.Module):
    """1 x 1 reduce, 3 x 3, 1 x 1 expand by 4, with a shortcut (ResNet-50/101)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int, dilation: int, norm: str) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = norm_layer(norm, width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, dilation, dilation, bias=False)
        self.bn2 = norm_layer(norm, width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = norm_layer(norm, cout)
        _zero_last_norm(self.bn3)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), norm_layer(norm, cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        return F.relu(self.bn3(self.conv3(y)) + self.shortcut(x))


# name -> (block type, units per stage conv2..conv5)
RESNETS: dict[str, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    'resnet18': (BasicBlock, (2, 2, 2, 2)),
    'resnet50': (Bottleneck, (3, 4, 6, 3)),
    'resnet101': (Bottleneck, (3, 4, 23, 3)),
}


def _stage(
    block: type[BasicBlock] | type[Bottleneck],
    cin: int,
    width: int,
    units: int,
    stride: int,
    norm: str,
) -> nn.Sequential:
    layers = [block(cin, width, stride, 1, norm)]
    layers += [block(width * block.expansion, width, 1, 1, norm) for _ in range(units - 1)]
    return nn.Sequential(*layers)


def init_conv_weights(module: nn.Module) -> None:
    """He initialisation for every convolution under ``module`` (biases to zero)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu')
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class ResNetTrunk(nn.Module):
    """ResNet conv1-conv4: (B, C_in, H, W) -> (B, 256 or 1024, ceil(H / 16), ceil(W / 16))."""

    stride = 16

    def __init__(self, depth: str, in_channels: int, norm: str = 'batch') -> None:
        super().__init__()
        if depth not in RESNETS:
            raise ConfigError(f'unknown ResNet {depth!r}; known: {sorted(RESNETS)}')
        block, units = RESNETS[depth]
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False),
            norm_layer(norm, 64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        self.conv2 = _stage(block, 64, 64, units[0], 1, norm)
        self.conv3 = _stage(block, 64 * block.expansion, 128, units[1], 2, norm)
        self.conv4 = _stage(block, 128 * block.expansion, 256, units[2], 2, norm)
        self.out_channels = 256 * block.expansion
        init_conv_weights(self)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv4(self.conv3(self.conv2(self.stem(x))))  # (B, C, H/16, W/16)


def resnet_conv5(depth: str, in_channels: int, norm: str = 'batch') -> tuple[nn.Sequential, int]:
    """The conv5 stage of ResNet ``depth`` at stride 1 (as the TF API runs it), He-initialised.

    Returns:
        The stage, (N, C_in, H, W) -> (N, 512 or 2048, H, W), and its output channels.
    """
    if depth not in RESNETS:
        raise ConfigError(f'unknown ResNet {depth!r}; known: {sorted(RESNETS)}')
    block, units = RESNETS[depth]
    stage = _stage(block, in_channels, 512, units[3], 1, norm)
    init_conv_weights(stage)
    return stage, 512 * block.expansion


class ResNetConv5Head(nn.Module):
    """ResNet conv5 on each crop (stride 1, as in the TF API), then average pooling.

    (R, C_in, 7, 7) -> (R, 512 or 2048).
    """

    def __init__(self, depth: str, in_channels: int, norm: str = 'batch') -> None:
        super().__init__()
        self.conv5, self.out_channels = resnet_conv5(depth, in_channels, norm)

    def forward(self, crops: Tensor) -> Tensor:
        return self.conv5(crops).mean(dim=(2, 3))  # (R, C)


def _pad_to_even(x: Tensor) -> Tensor:
    # Zero row/column at the far end of an odd size, so that a stride-2 stage gives
    # ceil(size / 2) cells as the ResNets do and the last grid cells are not dropped.
    pad_rows, pad_cols = x.shape[-2] % 2, x.shape[-1] % 2
    return F.pad(x, (0, pad_cols, 0, pad_rows)) if pad_rows or pad_cols else x


class LightBackbone(nn.Module):
    """A small residual net for CPU real time, at stride 8 or 16.

    Downsampling uses 2 x 2 stride-2 convolutions, so that a feature cell's receptive field is
    centred on the block of grid cells it stands for (3 x 3 stride-2 convolutions shift it by
    half an input cell per stage, which matters for pedestrians a few cells wide). At
    ``stride`` 8 the stride-16 stage is upsampled and added to the stride-8 one (one top-down
    step, as in a feature pyramid), which gives anchors and crops 1.2 m spacing at 0.15 m cells
    with the context of the deeper stage.
    """

    def __init__(
        self,
        in_channels: int,
        widths: tuple[int, int, int, int] = (24, 32, 64, 128),
        blocks: tuple[int, int, int, int] = (0, 1, 2, 2),
        out_channels: int = 96,
        stride: int = 8,
        norm: str = 'batch',
    ) -> None:
        super().__init__()
        if len(widths) != 4 or len(blocks) != 4:
            raise ConfigError(
                f'light backbone needs 4 widths and 4 block counts, got {widths} and {blocks}'
            )
        if stride not in (8, 16):
            raise ConfigError(f'light backbone stride must be 8 or 16 cells, got {stride}')
        self.stride = stride
        stages = []
        cin = in_channels
        for i, (width, count) in enumerate(zip(widths, blocks)):
            # The stem sees raw cells: a 4 x 4 stride-2 kernel (centred like the 2 x 2 ones)
            # instead of a bare patchify.
            k, p = (4, 1) if i == 0 else (2, 0)
            layers: list[nn.Module] = [
                nn.Conv2d(cin, width, k, 2, p, bias=False),
                norm_layer(norm, width),
                nn.ReLU(inplace=True),
            ]
            layers += [BasicBlock(width, width, 1, 1, norm) for _ in range(count)]
            stages.append(nn.Sequential(*layers))
            cin = width
        self.stages = nn.ModuleList(stages)
        if stride == 8:
            self.lateral = nn.Conv2d(widths[2], out_channels, 1)
            self.top = nn.Conv2d(widths[3], out_channels, 1)
            self.smooth = nn.Sequential(
                nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False),
                norm_layer(norm, out_channels),
                nn.ReLU(inplace=True),
            )
        else:
            self.top = nn.Conv2d(widths[3], out_channels, 1)
        self.out_channels = out_channels
        init_conv_weights(self)

    def forward(self, x: Tensor) -> Tensor:
        c8 = x
        for stage in self.stages[:3]:
            c8 = stage(_pad_to_even(c8))  # (B, w2, ceil(H/8), ceil(W/8))
        c16 = self.stages[3](_pad_to_even(c8))  # (B, w3, ceil(H/16), ceil(W/16))
        if self.stride == 16:
            return F.relu(self.top(c16))
        up = F.interpolate(self.top(c16), scale_factor=2.0, mode='nearest')
        # Odd stride-8 sizes: the upsampled map is one cell longer; crop it.
        up = up[..., : c8.shape[-2], : c8.shape[-1]]
        return self.smooth(self.lateral(c8) + up)  # (B, out, ceil(H/8), ceil(W/8))


class LightBoxHead(nn.Module):
    """A light second stage: 1 x 1 reduction, then two fully connected layers on the crop.

    (R, C_in, 7, 7) -> (R, hidden). Flattening keeps where in the crop a feature is, which the
    box regression needs.
    """

    def __init__(
        self,
        in_channels: int,
        crop_size: int = 7,
        reduced_channels: int = 48,
        hidden: int = 256,
    ) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(in_channels, reduced_channels, 1)
        self.fc1 = nn.Linear(reduced_channels * crop_size * crop_size, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.out_channels = hidden
        init_conv_weights(self)
        for fc in (self.fc1, self.fc2):
            nn.init.kaiming_uniform_(fc.weight, a=math.sqrt(5.0))
            nn.init.zeros_(fc.bias)

    def forward(self, crops: Tensor) -> Tensor:
        y = F.relu(self.reduce(crops)).flatten(1)  # (R, reduced * 7 * 7)
        return F.relu(self.fc2(F.relu(self.fc1(y))))  # (R, hidden)

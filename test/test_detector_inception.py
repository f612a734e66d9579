"""Inception v2 as faster_rcnn_inception_v2 splits it: the trunk to Mixed_4e, the Mixed_5 head."""

from __future__ import annotations

import pytest
import torch

from topnet_ros.detector.inception import (
    BOX_HEAD_BLOCKS,
    FIRST_STAGE_BLOCKS,
    MIXED_BLOCKS,
    InceptionV2Mixed5Head,
    InceptionV2Trunk,
    Mixed,
    scaled_depth,
)

# The published depths: every block's output channels (BN-Inception, its Table 1).
PUBLISHED = {
    'Mixed_3b': 256,
    'Mixed_3c': 320,
    'Mixed_4a': 576,
    'Mixed_4b': 576,
    'Mixed_4c': 576,
    'Mixed_4d': 576,
    'Mixed_4e': 576,
    'Mixed_5a': 1024,
    'Mixed_5b': 1024,
    'Mixed_5c': 1024,
}


def test_blocks_have_the_published_depths() -> None:
    cin = 192  # Conv2d_2c_3x3
    for name in FIRST_STAGE_BLOCKS + BOX_HEAD_BLOCKS:
        block = Mixed(cin, MIXED_BLOCKS[name], 'batch')
        assert block.out_channels == PUBLISHED[name], name
        cin = block.out_channels
    trunk = InceptionV2Trunk(5)
    assert trunk.out_channels == 576 and trunk.stride == 16
    assert InceptionV2Mixed5Head(576).out_channels == 1024


@pytest.mark.parametrize('channels', [3, 4, 5, 12])
def test_trunk_takes_any_number_of_layers_to_stride_16(channels: int) -> None:
    torch.manual_seed(0)
    trunk = InceptionV2Trunk(channels, depth_multiplier=0.25).eval()
    # Mixed_4e at 0.25: 96, 192, 192, 96 -> 24 + 48 + 48 + 24.
    assert trunk.out_channels == 144
    with torch.no_grad():
        even = trunk(torch.rand(1, channels, 64, 80))
        odd = trunk(torch.rand(1, channels, 50, 33))
    assert even.shape == (1, 144, 4, 5)
    assert odd.shape == (1, 144, 4, 3)  # ceil(50 / 16), ceil(33 / 16): no cell dropped


def test_depthwise_multiplier_follows_the_input_channels() -> None:
    # The separable first layer: a depthwise 7 x 7 with 8 outputs per input channel (the TF
    # API's for RGB), fewer where that would exceed the 64 channels it feeds; then 1 x 1.
    for channels, depthwise in ((3, 24), (4, 32), (5, 40), (12, 60)):
        stem = InceptionV2Trunk(channels).stem
        assert stem[0].groups == channels and stem[0].out_channels == depthwise
        assert stem[1].out_channels == 64


def test_mixed5_head_halves_the_crop_and_pools_it() -> None:
    torch.manual_seed(0)
    head = InceptionV2Mixed5Head(144, depth_multiplier=0.25).eval()
    crops = torch.rand(3, 144, 7, 7)
    with torch.no_grad():
        assert head.mixed[0](crops).shape[-2:] == (4, 4)  # Mixed_5a: stride 2, 'same'
        out = head(crops)
    # Mixed_5c at 0.25: 352, 320, 224, 128 -> 88 + 80 + 56 + 32.
    assert out.shape == (3, 256) and head.out_channels == 256
    torch.testing.assert_close(out, head.mixed(crops).mean(dim=(2, 3)))


def test_depths_never_fall_below_the_minimum() -> None:
    assert scaled_depth(64, 0.1) == 16 and scaled_depth(352, 0.5) == 176
    assert InceptionV2Trunk(5, depth_multiplier=0.05).out_channels == 4 * 16


def test_average_pooling_counts_only_cells_in_the_map() -> None:
    # TF's 'SAME' average pooling: a constant map stays constant at its border.
    pool = Mixed(4, MIXED_BLOCKS['Mixed_3b'], 'batch').pool
    torch.testing.assert_close(pool(torch.ones(1, 4, 5, 5)), torch.ones(1, 4, 5, 5))


@pytest.mark.parametrize('norm', ['batch', 'frozen', 'group'])
def test_every_norm_trains_and_infers_per_image(norm: str) -> None:
    torch.manual_seed(0)
    trunk = InceptionV2Trunk(5, norm, depth_multiplier=0.25).train()
    head = InceptionV2Mixed5Head(trunk.out_channels, norm, depth_multiplier=0.25).train()
    image = torch.rand(1, 5, 64, 64)
    crops = trunk(image).repeat(2, 1, 2, 2)[:, :, :7, :7]  # (2, 144, 7, 7) from the 4 x 4 map
    loss = head(crops).square().mean()
    loss.backward()
    grads = [p.grad for p in trunk.parameters() if p.grad is not None]
    assert bool(torch.isfinite(loss)) and grads
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    trunk.eval()
    with torch.no_grad():
        alone = trunk(image)
        batched = trunk(torch.cat([image, torch.rand_like(image)]))[:1]
    # Per image: a batch statistic would move every value by O(1); the 20 normalised layers
    # in a row without shortcuts leave only float noise (1e-5 on values of order 1).
    torch.testing.assert_close(alone, batched, rtol=1e-3, atol=1e-4)

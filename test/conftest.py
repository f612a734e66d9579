"""Shared test set-up: one thread, DDS on localhost in a private domain, sample data."""

from __future__ import annotations

import os
from pathlib import Path

# Before anything imports torch, numba or rclpy.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 90 + 10))
os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
os.environ.setdefault('NUMBA_NUM_THREADS', '1')

import pytest

ROOT = Path(__file__).resolve().parent.parent
KITTI_SAMPLES = ROOT.parent / 'shared' / 'kitti-samples'


@pytest.fixture(scope='session', autouse=True)
def _one_thread() -> None:
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


@pytest.fixture(scope='session')
def kitti_samples() -> Path:
    """The three real KITTI frames in ../shared/kitti-samples (skips where absent)."""
    if not (KITTI_SAMPLES / 'training' / 'velodyne').is_dir():
        pytest.skip('../shared/kitti-samples is not here')
    return KITTI_SAMPLES

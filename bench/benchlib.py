"""What several bench scripts share: the CPU's description and a stand-in scan."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np

from topnet_ros.pipeline import cpu_has_fast_bf16


def cpu_info() -> tuple[str, set[str]]:
    """The first CPU's model name and flags from /proc/cpuinfo (the platform's name and no
    flags where it cannot be read)."""
    name, flags = '', set()
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            key, _, value = line.partition(':')
            if key.strip() == 'model name' and not name:
                name = value.strip()
            elif key.strip() == 'flags':
                flags = set(value.split())
                break
    except OSError:
        pass
    return name or platform.processor() or platform.machine(), flags


def cpu_label() -> str:
    """'model name, N cores, AVX2 / AVX-512, native bf16 or not' of this machine."""
    name, flags = cpu_info()
    vector = 'AVX-512' if 'avx512f' in flags else 'AVX2' if 'avx2' in flags else 'no AVX2'
    bf16 = 'native bf16' if cpu_has_fast_bf16() else 'no native bf16'
    return f'{name}, {os.cpu_count()} cores, {vector}, {bf16}'


def cpu_name() -> str:
    """The CPU's model name and the vector extensions that matter to inference speed."""
    name, flags = cpu_info()
    wanted = ('avx2', 'fma', 'avx512f', 'avx512_vnni', 'avx_vnni', 'avx512_bf16', 'amx_bf16')
    have = [f for f in wanted if f in flags]
    return f'{name} [{" ".join(have) or "no AVX2"}]; native bf16: {cpu_has_fast_bf16()}'


def random_scan(n: int = 120_000) -> np.ndarray:
    """(n, 4) float32 points uniform in a 120 x 120 x 2.8 m box, seed 0: a KITTI-sized
    stand-in where no real scan is at hand."""
    rng = np.random.default_rng(0)
    points = np.column_stack(
        [
            rng.uniform(-60, 60, n),
            rng.uniform(-60, 60, n),
            rng.uniform(-1.8, 1.0, n),
            rng.uniform(0, 1, n),
        ]
    )
    return points.astype(np.float32)

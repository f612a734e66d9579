"""The core imports neither rclpy nor rosbags (DESIGN.md, rules of the house)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Only these may import ROS or rosbags; everything else in topnet_ros is the core.
NOT_CORE = {'node', 'replay', 'kitti2bag', 'cli'}

BLOCKER = """
import importlib, importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('rclpy', 'rosbags', 'tf2_ros'):
            raise ImportError(f'{name} is blocked: the core must not import it')
        return None
sys.meta_path.insert(0, Block())
for module in sys.argv[1:]:
    importlib.import_module(module)
print('imported', len(sys.argv) - 1)
"""


def core_modules() -> list[str]:
    modules = []
    for path in sorted((ROOT / 'topnet_ros').rglob('*.py')):
        parts = path.relative_to(ROOT).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        if len(parts) == 2 and parts[1] in NOT_CORE:
            continue
        modules.append('.'.join(parts))
    return modules


def test_core_modules_import_without_ros() -> None:
    modules = core_modules()
    assert 'topnet_ros.config' in modules and 'topnet_ros.node' not in modules
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER, *modules], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr
    assert f'imported {len(modules)}' in result.stdout


def test_msg_adapters_import_without_rosbags() -> None:
    # rosbags is imported by msg_adapters.typestore only when a typestore is asked for.
    modules = ['msg_adapters'] + [
        f'msg_adapters.{p.stem}' for p in sorted((ROOT / 'msg_adapters').glob('*.py'))
        if p.stem != '__init__'
    ]  # fmt: skip
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER, *modules], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr


def test_blocker_really_blocks() -> None:
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER, 'rosbags'], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode != 0 and 'blocked' in result.stderr

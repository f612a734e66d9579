"""The import rules of the house are directory rules (docs/architecture.md).

- the core (``topnet_ros/`` outside ``commands/``, ``node.py`` and ``__main__.py``) imports
  neither rclpy, tf2_ros nor rosbags, and never a command;
- only ``topnet_ros/node.py`` imports rclpy and tf2_ros;
- rosbags only in ``msg_adapters/typestore.py`` and ``topnet_ros/commands/``;
- ``topnet_ros.boxes``, ``topnet_ros.data.kitti`` and ``msg_adapters`` import no torch (the
  torch box geometry is ``topnet_ros.detector.box_ops``).

Two checks: importing every core module in a process where the forbidden modules are blocked
(what runs at import time), and a scan of every import statement, lazy ones inside functions
included (what runs later).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / 'topnet_ros'

BLOCKER = """
import importlib, importlib.abc, sys
BLOCKED = ('rclpy', 'rosbags', 'tf2_ros')
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in BLOCKED or name.startswith('topnet_ros.commands'):
            raise ImportError(f'{name} is blocked: the core must not import it')
        return None
sys.meta_path.insert(0, Block())
for module in sys.argv[1:]:
    importlib.import_module(module)
print('imported', len(sys.argv) - 1)
"""


def layer(path: Path) -> str:
    """'node', 'main', 'commands' or 'core' for a file of topnet_ros/."""
    rel = path.relative_to(PACKAGE)
    if rel.parts[0] == 'commands':
        return 'commands'
    return {'node.py': 'node', '__main__.py': 'main'}.get(str(rel), 'core')


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def core_modules() -> list[str]:
    return [module_name(p) for p in sorted(PACKAGE.rglob('*.py')) if layer(p) == 'core']


def imported_modules(source: str) -> set[str]:
    """Every module an import statement of ``source`` names (absolute imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            names.update(f'{node.module}.{alias.name}' for alias in node.names)
    return names


def violations(path: Path, names: set[str]) -> list[str]:
    """The rules ``path`` breaks by importing ``names``."""
    where = layer(path)
    found = []
    for name in sorted(names):
        top = name.split('.')[0]
        if top in ('rclpy', 'tf2_ros') and where != 'node':
            found.append(f'{name}: only topnet_ros/node.py imports {top}')
        if top == 'rosbags' and where not in ('commands',):
            found.append(f'{name}: rosbags only in the commands and msg_adapters/typestore.py')
        if name.startswith('topnet_ros.commands') and where == 'core':
            found.append(f'{name}: the core never imports a command')
    return found


def test_core_modules_import_without_ros_or_commands() -> None:
    modules = core_modules()
    assert 'topnet_ros.config' in modules and 'topnet_ros.pipeline' in modules
    assert not any(m.startswith('topnet_ros.commands') or m == 'topnet_ros.node' for m in modules)
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER, *modules], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr
    assert f'imported {len(modules)}' in result.stdout


def test_no_module_breaks_the_import_rules() -> None:
    broken = {
        str(p.relative_to(ROOT)): v
        for p in sorted(PACKAGE.rglob('*.py'))
        if (v := violations(p, imported_modules(p.read_text())))
    }
    assert broken == {}


@pytest.mark.parametrize(
    ('relative', 'statement', 'rule'),
    [
        ('config.py', 'from topnet_ros.commands.progress import Progress', 'never imports'),
        ('data/kitti.py', 'import rosbags.rosbag2', 'rosbags only'),
        ('commands/replay.py', 'import rclpy', 'only topnet_ros/node.py'),
        ('pipeline.py', 'def f():\n    import tf2_ros\n', 'only topnet_ros/node.py'),
    ],
)
def test_the_scan_catches_a_broken_rule(relative: str, statement: str, rule: str) -> None:
    path = PACKAGE / relative
    assert violations(path, imported_modules(path.read_text())) == []
    found = violations(path, imported_modules(path.read_text() + '\n' + statement))
    assert any(rule in v for v in found), found


def msg_adapter_modules() -> list[str]:
    return ['msg_adapters'] + [
        f'msg_adapters.{p.stem}'
        for p in sorted((ROOT / 'msg_adapters').glob('*.py'))
        if p.stem != '__init__'
    ]


def test_msg_adapters_import_without_rosbags() -> None:
    # rosbags is imported by msg_adapters.typestore only when a typestore is asked for.
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER, *msg_adapter_modules()],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr


TORCH_PROBE = """
import importlib, sys
for module in sys.argv[1:]:
    importlib.import_module(module)
print('torch' in sys.modules)
"""


def imports_torch(modules: list[str]) -> bool:
    """Whether importing ``modules`` in a fresh interpreter pulls torch in."""
    result = subprocess.run(
        [sys.executable, '-c', TORCH_PROBE, *modules], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.split()[-1] == 'True'


def test_boxes_kitti_and_msg_adapters_import_without_torch() -> None:
    assert not imports_torch(['topnet_ros.boxes', 'topnet_ros.data.kitti', *msg_adapter_modules()])


def test_torch_probe_sees_torch() -> None:
    assert imports_torch(['topnet_ros.detector.box_ops'])


@pytest.mark.parametrize('module', ['rosbags', 'topnet_ros.commands.progress'])
def test_blocker_really_blocks(module: str) -> None:
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER, module], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode != 0 and 'blocked' in result.stderr

"""The ament_python layout is what colcon and `ros2 run` need."""

from __future__ import annotations

import configparser
import runpy
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from unittest import mock

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope='module')
def setup_kwargs() -> dict:
    captured: dict = {}
    with mock.patch('setuptools.setup', lambda **kw: captured.update(kw)):
        runpy.run_path(str(ROOT / 'setup.py'), run_name='__main__')
    return captured


def test_packages_are_the_two_and_not_tests(setup_kwargs: dict) -> None:
    packages = set(setup_kwargs['packages'])
    assert {'topnet_ros', 'topnet_ros.grid', 'topnet_ros.detector', 'topnet_ros.data'} <= packages
    assert 'msg_adapters' in packages
    assert not any(p == 'test' or p.startswith(('test.', 'bench', 'tools')) for p in packages)


def test_data_files_for_colcon(setup_kwargs: dict) -> None:
    data = {dest: files for dest, files in setup_kwargs['data_files']}
    assert data['share/ament_index/resource_index/packages'] == ['resource/topnet_ros']
    assert data['share/topnet_ros'] == ['package.xml']
    assert 'launch/detector.launch.py' in data['share/topnet_ros/launch']
    assert 'config/detector.yaml' in data['share/topnet_ros/config']
    for files in data.values():
        for name in files:
            assert (ROOT / name).is_file(), name


def test_console_scripts(setup_kwargs: dict) -> None:
    scripts = dict(s.split(' = ') for s in setup_kwargs['entry_points']['console_scripts'])
    assert scripts == {
        'detector': 'topnet_ros.node:main',
        'topnet': 'topnet_ros.commands.cli:main',
    }


def test_setup_cfg_puts_scripts_where_ros2_run_looks() -> None:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'setup.cfg')
    assert cfg['develop']['script_dir'] == '$base/lib/topnet_ros'
    assert cfg['install']['install_scripts'] == '$base/lib/topnet_ros'


def test_package_xml() -> None:
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == 'topnet_ros'
    assert root.find('export').findtext('build_type') == 'ament_python'
    deps = {e.text for e in root.findall('exec_depend')}
    assert {'rclpy', 'sensor_msgs', 'nav_msgs', 'std_msgs', 'geometry_msgs',
            'visualization_msgs', 'diagnostic_msgs', 'vision_msgs', 'python3-numpy',
            'python3-yaml'} <= deps  # fmt: skip
    assert (ROOT / 'resource' / 'topnet_ros').is_file()


def test_pyproject_has_no_project_table() -> None:
    text = (ROOT / 'pyproject.toml').read_text()
    assert '[project]' not in text


def test_topnet_help_lists_subcommands() -> None:
    from topnet_ros.commands.cli import available_commands

    result = subprocess.run(
        [sys.executable, '-m', 'topnet_ros.commands.cli', '--help'], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    names = list(available_commands())
    for name in names:
        assert name in result.stdout
    for name in names:
        sub = subprocess.run(
            [sys.executable, '-m', 'topnet_ros.commands.cli', name, '--help'],
            capture_output=True, text=True,
        )  # fmt: skip
        assert sub.returncode == 0, f'topnet {name} --help: {sub.stderr}'
        assert f'usage: topnet {name}' in sub.stdout

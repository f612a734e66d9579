#!/usr/bin/env bash
# colcon in a venv of its own, .venv-colcon, for test/test_colcon_install.py: colcon-core pins
# setuptools<80, so installing it into .venv would downgrade the setuptools there. A .pth file
# puts .venv's site-packages after this venv's own, so that what colcon installs (its scripts'
# shebang is this venv's python) finds rclpy, the messages, numpy and torch, as a ROS
# install's scripts find them in /usr/lib/python3. Only that one directory is added: .venv's
# .pth files (the editable topnet_ros, the ROS wheels' LD_LIBRARY_PATH bootstrapper) do not
# run here, so the installed package is the one imported and the caller sets LD_LIBRARY_PATH.
# Idempotent: a quick no-op once the pinned packages are in; exit 3 where pip cannot get them.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
VENV=.venv-colcon
RUNTIME=${RUNTIME_VENV:-.venv}
# colcon-ros: the ament_python build type (it brings colcon-python-setup-py and the
# recursive crawl that --base-paths needs); colcon-bash: install/setup.bash.
PACKAGES=(
    colcon-core==0.21.3
    colcon-ros==0.5.0
    colcon-python-setup-py==0.2.9
    colcon-recursive-crawl==0.2.3
    colcon-bash==0.5.0
    'setuptools>=30.3,<80'
)

if [ ! -x "$RUNTIME/bin/python" ]; then
    echo "colcon_venv.sh: $RUNTIME/bin/python is missing (make install first)" >&2
    exit 1
fi
if [ ! -x "$VENV/bin/colcon" ] || [ "$(cat "$VENV/.stamp" 2>/dev/null)" != "${PACKAGES[*]}" ]; then
    [ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
    # pip must not see (nor touch) .venv's packages through the .pth file.
    rm -f "$VENV"/lib/python3*/site-packages/zz_runtime_venv.pth
    if ! "$VENV/bin/python" -m pip install -q --disable-pip-version-check "${PACKAGES[@]}"; then
        echo "colcon_venv.sh: pip could not install ${PACKAGES[*]}" >&2
        exit 3
    fi
    echo "${PACKAGES[*]}" > "$VENV/.stamp"
fi
# Always rewritten: cheap, and it follows $RUNTIME.
site='import sys, sysconfig; print(sysconfig.get_path("purelib"), "%d.%d" % sys.version_info[:2])'
read -r runtime_site runtime_version < <("$RUNTIME/bin/python" -c "$site")
read -r own_site own_version < <("$VENV/bin/python" -c "$site")
if [ "$runtime_version" != "$own_version" ]; then
    echo "colcon_venv.sh: $RUNTIME is Python $runtime_version, $VENV $own_version" >&2
    exit 1
fi
echo "$runtime_site" > "$own_site/zz_runtime_venv.pth"

#!/usr/bin/env bash
# The main job on the built-in default; grows with the project.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/topnet --help

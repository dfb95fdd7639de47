#!/usr/bin/env bash
# Install boxgrasp into .venv and run the demo.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
. .venv/bin/activate
pip install -q --upgrade pip
pip install -q torch==2.13.0
pip install -q -e .
export MUJOCO_GL="${MUJOCO_GL:-egl}"
boxgrasp demo "$@"

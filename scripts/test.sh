#!/usr/bin/env bash
# Install everything the test suite needs into .venv, lint, then run the tests.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
. .venv/bin/activate
pip install -q --upgrade pip
# torch pinned first, so no dependency picks another build (on this project's machines the pin
# resolves to the CPU wheel they hold; elsewhere see the README for the CPU index).
pip install -q torch==2.13.0
pip install -q -e ".[test]"
ruff check .
ruff format --check .
export MUJOCO_GL="${MUJOCO_GL:-egl}"
python -m pytest -q "$@"

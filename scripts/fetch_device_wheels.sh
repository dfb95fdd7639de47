#!/usr/bin/env bash
# Download, here, the wheels that scripts/device_train.sh installs on a GPU machine lent by the
# workplace's device tool (Python 3.12, x86-64, no package index there; it already has torch,
# numpy, scipy, opencv, safetensors, tqdm, matplotlib). They land in .whl/ (git-ignored),
# about 22 MB. Versions are this project's, as pinned by what its tests run with here.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
for pkg in mujoco==4.1.0 mujoco-core==4.1.0 mujoco-studio==4.1.0 glfw==2.11.1 pyopengl==4.0.0 \
    gymnasium==1.4.0 farama-notifications==0.0.6 trimesh==5.2.5 fast_simplification==0.2.0; do
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_24_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 -d .whl "$pkg"
done
ls -1 .whl

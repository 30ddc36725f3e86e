#!/usr/bin/env bash
# Here, before a device run: the packages the GPU machine's image lacks, as wheels into .whl (git-ignored),
# for its Python 3.12 on x86-64 (the device tool's README). benchmarks/gpu_run.sh installs them there.
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf .whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
    kornia==0.9.2 kornia_rs==0.2.0 pytorch_kinematics==0.10.0 arm_pytorch_utilities==0.5.0 pytorch_seed==0.2.0
ls -l .whl

#!/usr/bin/env bash
# Download the wheels a GPU machine without internet lacks into .whl/ (git-ignored), for
# Python 3.12 on x86-64 Linux; scripts/gpu_check.sh installs them there. pbf's own needs (NumPy,
# SciPy, h5py, click, PyYAML, tqdm) and CuPy are expected on that machine; `pbf sweep` also needs
# dask.distributed, and the gpu tests run under pytest-timeout.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
    dask==2026.11.0 distributed==2026.11.0 partd==1.4.2 locket==1.0.0 tornado==6.6.2 \
    tblib==3.2.2 zict==3.0.0 pytest-timeout==2.4.0
ls .whl

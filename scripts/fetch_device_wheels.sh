#!/usr/bin/env bash
# Download, on this (CPU) machine, the wheels the GPU machine's Python 3.12 lacks, into .whl/
# (git-ignored); the device call carries .whl and scripts/gpu_check.sh installs them.
# The device image has CuPy, NumPy, SciPy, h5py, click, PyYAML, tqdm, pytest, hypothesis and
# matplotlib; `pbf sweep` also needs dask.distributed, which it lacks, and the gpu tests run under
# pytest-timeout (one hang must not eat the call), which it may lack.
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
    dask==2026.11.0 distributed==2026.11.0 partd==1.4.2 locket==1.0.0 tornado==6.6.2 \
    tblib==3.2.2 zict==3.0.0 pytest-timeout==2.4.0
ls .whl

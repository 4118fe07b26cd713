#!/usr/bin/env bash
# Download the wheels a GPU machine without internet lacks, for Python 3.12 on x86-64 Linux;
# scripts/gpu_check.sh installs them there. pbf's own needs (NumPy, SciPy, h5py, click, PyYAML,
# tqdm) and CuPy are expected on that machine; `pbf sweep` also needs dask.distributed, the gpu
# tests run under pytest-timeout, scripts/cpu_scaling.py runs SPlisHSPlasH (pysplishsplash), and
# mesh obstacles need trimesh and rtree (pbfcli[mesh]).
# The cpu backend needs Numba, which that machine's image has (with llvmlite); a newer one is
# fetched apart in case it is too old (below 0.61):
#   .whl/        the above (about 9 MiB)
#   .whl-numba/  numba and llvmlite (about 61 MiB): with .whl/ more than one call carries
#                (64 MiB), so carry it in a call of its own first (`gpu_check.sh wheels`); what
#                it installs stays in /tmp/pbf-wheels for the later calls on that machine
set -euo pipefail
cd "$(dirname "$0")/.."
download() {
    local dest=$1
    shift
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        --platform manylinux1_x86_64 -d "$dest" "$@"
}
download .whl dask==2026.11.0 distributed==2026.11.0 partd==1.4.2 locket==1.0.0 tornado==6.6.2 \
    tblib==3.2.2 zict==3.0.0 pytest-timeout==2.4.0 pysplishsplash==2.19.0 trimesh==5.2.5 \
    rtree==1.4.1
download .whl-numba numba==0.68.1 llvmlite==0.50.0
du -sh .whl .whl-numba
ls .whl .whl-numba

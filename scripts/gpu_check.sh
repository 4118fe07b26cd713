#!/usr/bin/env bash
# The script run on the GPU machine (the device tool): environment report, the gpu tests and
# `pbf bench` in float32 and float64, the GPU sweep. Each step's output is $OUT/STEP.log as it
# runs (kept if the call is cut short), its other files $OUT/STEP.tgz once the step ends
# (the device returns at most 8 files). Usage: scripts/gpu_check.sh [env] [test] [bench] [bench10M] [sweep]
# [lanes] [patched] [profile] [divergence]  (default: env test bench bench10M; PBF_COUNTS defaults to 2k,12k,27k,80k,1M).
# Run scripts/fetch_device_wheels.sh here first and carry .whl (dask for the sweep).
set -u -o pipefail
export PYTHONUNBUFFERED=1
FINAL_OUT=${OUT:-/tmp/pbf_out}
mkdir -p "$FINAL_OUT"
REPO=$(cd "$(dirname "$0")/.." && pwd)
steps=${*:-env test bench bench10M}
COUNTS=${PBF_COUNTS:-2k,12k,27k,80k,1M}

# Wheels the device's Python lacks travel in .whl/ (git-ignored).
if compgen -G "$REPO/.whl/*.whl" >/dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site "$REPO"/.whl/*.whl && export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
# The checkout itself, uninstalled: pbfcli reads kernels/ next to the package.
export PYTHONPATH=$REPO${PYTHONPATH:+:$PYTHONPATH}

for step in $steps; do
OUT=${PBF_LOGS:-/tmp/pbf_logs}/$step
mkdir -p "$OUT"
exec 3>&1 1> >(tee -a "$FINAL_OUT/$step.log" >&3) 2>&1
case $step in
env)
    { python3 --version; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
      python3 -m pip list 2>/dev/null | grep -i -E '^(cupy|numpy|scipy|h5py|click|pyyaml|tqdm|pytest) '
    } 2>&1 ;;
test)
    # every test marked gpu (parity, extremes, resume, failures); CI compile-checks the kernels
    # (most telling first; verdicts stream with -v, pytest-timeout keeps one hang from eating all)
    per_test=; python3 -c "import pytest_timeout" 2>/dev/null && per_test=--timeout=120
    (cd "$REPO" && timeout ${PBF_TEST_TIMEOUT:-420} python3 -m pytest -v --tb=short -rfEs \
        -p no:cacheprovider $per_test --durations=12 -m gpu tests/test_gpu_parity.py \
        tests/test_extremes.py tests/test_resume.py tests/test_failures.py tests/) 2>&1 ;;
bench)
    for precision in ${PBF_BENCH_PRECISIONS:-float32 float64}; do
        (cd /tmp && python3 -m pbfcli.cli bench --counts "$COUNTS" --backend gpu \
            --precision $precision --json "$OUT/bench_$precision.json") 2>&1
    done ;;
bench10M)
    # 10M particles must fit on one card (DESIGN §8): a short run
    (cd /tmp && python3 -m pbfcli.cli bench --counts 10M --steps 20 --backend gpu \
        --json "$OUT/bench_10M.json") 2>&1 ;;
sweep)
    # the dam break's iterations x substeps trade on GPU 0 (docs/accuracy.md)
    (cd /tmp && timeout ${PBF_SWEEP_TIMEOUT:-300} python3 -m pbfcli.cli sweep \
        "$REPO/configs/sweeps/dam_break_gpu.toml" --gpus 0 -o /tmp/gpu_sweep -q) 2>&1
    cp /tmp/gpu_sweep/*.csv /tmp/gpu_sweep/*.json /tmp/gpu_sweep/*.png "$OUT"/ 2>/dev/null ;;
lanes)
    # ms/step for every lane count of the neighbour loops against the rule (kernels.lanes_for)
    (cd /tmp && timeout ${PBF_LANES_TIMEOUT:-240} python3 "$REPO/scripts/lanes_sweep.py" \
        ${PBF_LANE_COUNTS:-2k,12k,27k,80k,250k,1M} float32) 2>&1 ;;
patched)
    # test and bench of this script on a copy of the checkout with every patches/*.patch
    # applied: one warm machine tests a waiting kernel change beside main (patches/README.md)
    rm -rf /tmp/pbf_patched && cp -r "$REPO" /tmp/pbf_patched \
        && (cd /tmp/pbf_patched && for f in patches/*.patch; do patch -p1 -s < "$f" || exit 1; done) \
        && OUT="$OUT" PBF_LOGS="$OUT/steps" PBF_BENCH_PRECISIONS=float32 \
            bash /tmp/pbf_patched/scripts/gpu_check.sh test bench 2>&1 ;;
profile)
    for count in 2k 80k 1M; do
        (cd /tmp && python3 "$REPO/scripts/stage_profile.py" $count float32) 2>&1
    done ;;
divergence)
    (cd /tmp && timeout 200 python3 "$REPO/scripts/divergence.py" "$REPO/configs/dam_break.toml" \
        300 50 simulation.precision=float64) 2>&1 ;;
*)
    echo "unknown step $step" ;;
esac
if [ -n "$(ls -A "$OUT")" ]; then  # files beside the log (JSON, CSV, plots)
    tar -czf "$FINAL_OUT/$step.tgz" -C "${PBF_LOGS:-/tmp/pbf_logs}" "$step"
fi
exec 1>&3 2>&3 3>&-
done

#!/usr/bin/env bash
# The checks that need an NVIDIA GPU, for anyone with one: run from a checkout,
#   bash scripts/gpu_check.sh [STEP ...]     (default: install test bench)
# Steps:
#   install   a fresh venv at $PBF_VENV (default /tmp/pbf-gpu-venv) that sees this Python's
#             packages (its CuPy), pbfcli installed into it non-editable; later steps use it
#   test      the `gpu` tests (parity with NumPy, extremes, resume, failures) of the installed copy
#   bench     `pbf bench` float32 and float64 (PBF_COUNTS, default 2k,12k,27k,80k,1M)
#   bench10M  a short bench at 10M particles (GPU memory per particle)
#   endtoend  `pbf bench --end-to-end` (PBF_E2E_COUNTS, default 16k,1M): the bench step beside
#             `pbf run`'s own path with a frame every 10 steps (PBF_E2E_REPEAT: --repeat N)
#   ncu       Nsight Compute on pbf_lambda and pbf_delta at 80k and 1M (what bounds them)
#   e2e       the packaged dam break at spacing 0.004 (840k particles) with dt = "auto"
#   sweep     the dam break's iterations x substeps trade on GPU 0 (needs dask.distributed)
#   lanes     ms/step for every lane count of the neighbour loops (scripts/lanes_sweep.py)
#   profile   time per stage (scripts/stage_profile.py)
#   solver    the solver options' trade on the dam break at 16k, 130k and 1M particles
#             (scripts/solver_trade.py: solver_trade.csv/json, solver_adaptive.csv/json; about
#             6 minutes: PBF_SOLVER_BUDGET = 300 s of runs, split over its three parts, each
#             starting no run once its share is spent); the plots and tables come from
#             `python scripts/solver_report.py $PBF_LOGS/solver` where matplotlib is installed
#   fountain  configs/fountain.toml (emitter and sink) on the GPU: the run, `pbf info`, the same
#             run killed at about half and resumed (every dataset compared with the whole run),
#             the rate it delivered, and a finer run (spacing 0.0125, about 8x the particles);
#             then its ms/step with the exchange on the device, through the host, and without
#             the emitter and sink (scripts/inflow_cost.py, at spacing 0.025 and 0.0125)
#   wheels    nothing but the wheel install below (a call that carries .whl-numba/ alone)
#   cpu_scaling  the cpu backend (Numba) against SPlisHSPlasH's PBF at 1, 2, 4, 8, 16 threads
#             (PBF_THREADS), 16,200 and ~250k particles (PBF_SCALING_SIZES 30,75 = a/30, a/75;
#             PBF_SCALING_STEPS 100,20): scripts/cpu_scaling.py, its table in cpu_scaling.md
#   wavemaker the piston wave maker against Biesel's transfer function at k d = 0.6, 1.0, 1.6
#             (scripts/wave_maker.py --backend gpu, PBF_WAVEMAKER_SPACING default 0.004 m: 38
#             particles over the 0.15 m depth, ~150k particles a case): wave_maker.md
#   startup   the 16,200-particle dam break (a = 0.25 m, dt 1 ms, 0.41 s, 42 frames) through
#             `pbf run` three times, the first with an empty CuPy kernel cache: each run's wall
#             time from process start to exit beside the summary pbf prints
# Each step's output goes to $PBF_LOGS/STEP.log (default ./gpu_check_logs) as it runs, its
# other files (JSON, CSV, plots) beside it. Wheels in .whl/ and .whl-numba/
# (scripts/fetch_device_wheels.sh) are installed first into /tmp/pbf-wheels, for a machine
# without internet; what an earlier call installed there stays.
set -u -o pipefail
export PYTHONUNBUFFERED=1
REPO=$(cd "$(dirname "$0")/.." && pwd)
LOGS=$(mkdir -p "${PBF_LOGS:-$PWD/gpu_check_logs}" && cd "${PBF_LOGS:-$PWD/gpu_check_logs}" && pwd)
VENV=${PBF_VENV:-/tmp/pbf-gpu-venv}
COUNTS=${PBF_COUNTS:-2k,12k,27k,80k,1M}
steps=${*:-install test bench}
PY=python3

for wheels in "$REPO/.whl" "$REPO/.whl-numba"; do
    if compgen -G "$wheels/*.whl" >/dev/null; then
        python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
            --target /tmp/pbf-wheels "$wheels"/*.whl
    fi
done
[ -d /tmp/pbf-wheels ] && export PYTHONPATH=/tmp/pbf-wheels${PYTHONPATH:+:$PYTHONPATH}
for step in $steps; do
    [ -x "$VENV/bin/pbf" ] && [ "$step" != install ] && PY=$VENV/bin/python
    out=$LOGS/$step
    mkdir -p "$out"
    {
    case $step in
    install)
        rm -rf "$VENV"
        python3 -m venv --system-site-packages "$VENV" || exit 1
        # a Python that is itself a venv keeps its packages (CuPy) in its own site-packages
        python3 -c "import site; print('\n'.join(site.getsitepackages()))" \
            > "$VENV/lib/python$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')/site-packages/host_python.pth"
        "$VENV/bin/pip" install -q --no-deps --no-build-isolation "$REPO" || exit 1
        PY=$VENV/bin/python
        nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
        (cd "$out" && "$PY" -P -c "import pbfcli, cupy; print('pbfcli', pbfcli.__version__, pbfcli.__file__); print('cupy', cupy.__version__)")
        (cd "$out" && "$VENV/bin/pbf" bench --counts 2k --steps 5 --backend gpu) ;;
    test)
        per_test=; "$PY" -c "import pytest_timeout" 2>/dev/null && per_test=--timeout=180
        (cd "$REPO" && timeout "${PBF_TEST_TIMEOUT:-540}" "$PY" -P -m pytest -v --tb=short -rfEs \
            -p no:cacheprovider $per_test --durations=12 -m gpu tests) ;;
    bench)
        for precision in ${PBF_BENCH_PRECISIONS:-float32 float64}; do
            (cd "$out" && "$PY" -P -m pbfcli.cli bench --counts "$COUNTS" --backend gpu \
                --precision "$precision" --json "$out/bench_$precision.json")
        done ;;
    endtoend)
        (cd "$out" && "$PY" -P -m pbfcli.cli bench --counts "${PBF_E2E_COUNTS:-16k,1M}" \
            --end-to-end --backend gpu ${PBF_E2E_REPEAT:+--repeat "$PBF_E2E_REPEAT"} \
            --json "$out/bench_end_to_end.json") ;;
    ncu)
        NCU=$(command -v ncu || ls /usr/local/cuda*/bin/ncu 2>/dev/null | head -1)
        [ -n "$NCU" ] || echo "no ncu (Nsight Compute) on this machine"
        for count in ${NCU:+80k 1M}; do
            (cd "$out" && timeout 240 "$NCU" -k 'regex:pbf_lambda|pbf_delta' --launch-skip 40 \
                --launch-count 2 --section SpeedOfLight --section Occupancy --section LaunchStats \
                --section MemoryWorkloadAnalysis --section WarpStateStats --section SchedulerStats \
                "$PY" -P "$REPO/scripts/stage_profile.py" $count float32)
        done ;;
    bench10M)
        (cd "$out" && "$PY" -P -m pbfcli.cli bench --counts 10M --steps 20 --backend gpu \
            --json "$out/bench_10M.json") ;;
    e2e)
        (cd "$out" && "$PY" -P -m pbfcli.cli run dam_break --set fluid.spacing=0.004 \
            --set 'simulation.dt="auto"' --backend gpu -o "$out/dam_break_auto.h5" --overwrite -q \
            && "$PY" -P -m pbfcli.cli info "$out/dam_break_auto.h5" && rm -f "$out/dam_break_auto.h5") ;;
    sweep)
        (cd "$out" && timeout "${PBF_SWEEP_TIMEOUT:-300}" "$PY" -P -m pbfcli.cli sweep \
            dam_break_gpu --gpus 0 -o "$out" -q) ;;
    lanes)
        (cd "$out" && timeout "${PBF_LANES_TIMEOUT:-240}" "$PY" -P "$REPO/scripts/lanes_sweep.py" \
            "${PBF_LANE_COUNTS:-2k,12k,27k,80k,250k,1M}" float32) ;;
    profile)
        for count in 2k 80k 1M; do
            (cd "$out" && "$PY" -P "$REPO/scripts/stage_profile.py" $count float32)
        done ;;
    solver)
        budget=${PBF_SOLVER_BUDGET:-300}  # seconds of runs in all: 55 % fixed, 15 % adaptive, 30 % auto
        options=${PBF_SOLVER_OPTIONS:-jacobi,cheb,warm,cheb_warm}
        trade=("$PY" -P "$REPO/scripts/solver_trade.py" --backend gpu --out "$out")
        # 1. fixed dt 1 ms: every resolution, 0.41 s (1M: 0.2 s and fewer iteration counts)
        "${trade[@]}" --dt-modes fixed --resolutions 30,60,120 --iterations 1,2,3,4,6,8,12,16 \
            --iterations-at "120:1,2,4,8" --duration-at "120:0.2" --options "$options" \
            --budget-s "$((budget * 55 / 100))"
        # 2. the adaptive solve to 0.1 %: iterations per step and cost, plain and Chebyshev
        "${trade[@]}" --target 0.1 --dt-modes fixed --resolutions 30,60,120 --iterations 100 \
            --duration-at "120:0.1" --duration 0.2 --options jacobi,cheb \
            --budget-s "$((budget * 15 / 100))"
        # 3. dt = "auto" (CFL 0.4)
        "${trade[@]}" --dt-modes auto --resolutions 30,60,120 --iterations 1,2,4,8,16 \
            --iterations-at "120:2,4" --duration-at "120:0.2" --options "$options" \
            --budget-s "$((budget * 30 / 100))"
        nvidia-smi --query-gpu=name --format=csv,noheader > "$out/card.txt" ;;
    fountain)
        run=("$PY" -P -m pbfcli.cli run fountain --backend gpu --overwrite -q)
        (cd "$out" && "${run[@]}" -o whole.h5 && "$PY" -P -m pbfcli.cli info whole.h5 \
            && { timeout -s KILL 3 "${run[@]}" -o part.h5; "$PY" -P -m pbfcli.cli run --resume \
                 fountain --backend gpu -o part.h5 -q; } \
            && "$PY" -P -c "
import h5py, numpy as np
def sets(p):
    out = {}
    with h5py.File(p, 'r') as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out
a, b = sets('whole.h5'), sets('part.h5')
same = a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
print('resumed file equals the whole run:', same)
with h5py.File('whole.h5', 'r') as f:
    phase, emitted, held = f['pbf/resume/inflow_' + str((len(f['VTKHDF/Steps/Values']) - 1) % 2)][1]
print('emitted', int(emitted), 'held steps', int(held), 'rate', emitted * 0.025 ** 3 / 1.5, 'm^3/s of 0.02')
" && "$PY" -P -m pbfcli.cli run fountain --backend gpu --overwrite -o fine.h5 \
                --set fluid.spacing=0.0125 && "$PY" -P -m pbfcli.cli info fine.h5 \
            && rm -f whole.h5 part.h5 fine.h5)
        "$PY" -P "$REPO/scripts/inflow_cost.py" \
            && "$PY" -P "$REPO/scripts/inflow_cost.py" --spacing 0.0125 --duration 0.5 ;;
    startup)
        cat > "$out/dam16k.toml" <<'SCENE'
[simulation]
duration = 0.41
dt = 0.001
iterations = 4
[fluid]
spacing = 0.008333333333333333
[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.25, 0.5, 0.075]
[physics]
relaxation = 0.01
[domain]
min = [0.0, 0.0, 0.0]
max = [1.0, 0.75, 0.075]
[output]
path = "dam16k.h5"
fps = 100
SCENE
        export CUPY_CACHE_DIR=$out/cupy_cache
        rm -rf "$CUPY_CACHE_DIR"
        for attempt in cold warm warm; do
            start=$EPOCHREALTIME
            (cd "$out" && "$VENV/bin/pbf" run dam16k.toml --backend gpu --overwrite)
            echo "$attempt cache: $(python3 -c "print(f'{$EPOCHREALTIME - $start:.2f}')") s wall, process start to exit"
        done
        (cd "$out" && "$VENV/bin/pbf" info dam16k.h5 | head -5; rm -rf dam16k.h5 cupy_cache)
        unset CUPY_CACHE_DIR ;;
    wheels)
        python3 -c "import numba, llvmlite; print('numba', numba.__version__, 'llvmlite', llvmlite.__version__)" ;;
    cpu_scaling)
        nproc
        "$PY" -c "import numba; print('numba', numba.__version__)"
        (cd "$out" && PBF_LOGS="$out" timeout "${PBF_SCALING_TIMEOUT:-570}" "$PY" -P \
            "$REPO/scripts/cpu_scaling.py" --threads "${PBF_THREADS:-1,2,4,8,16}" \
            --sizes "${PBF_SCALING_SIZES:-30,75}" --steps "${PBF_SCALING_STEPS:-100,20}") ;;
    wavemaker)
        (cd "$out" && timeout "${PBF_WAVEMAKER_TIMEOUT:-570}" "$PY" -P "$REPO/scripts/wave_maker.py" \
            --backend gpu --spacing "${PBF_WAVEMAKER_SPACING:-0.004}" --out "$out/wave_maker.md") ;;
    *)
        echo "unknown step $step" ;;
    esac
    } 2>&1 | tee "$LOGS/$step.log"
    rmdir "$out" 2>/dev/null
done

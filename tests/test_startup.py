"""Start-up: a command loads only what its path uses (checked in a fresh interpreter), the
writer's checksum needs no compiler, and the kernels' source is the same text in every process
(CuPy's disk cache of compiled modules is keyed by it)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from pbfcli.trajectory import checksum
from tests.scenes import scene_text

#: words per row of the checksum's column sums (65535): sizes on either side of its multiples
ROW_BYTES = 2 * checksum.MODULUS


@pytest.mark.parametrize("n_bytes", [ROW_BYTES - 1, ROW_BYTES, ROW_BYTES + 1, ROW_BYTES + 2,
                                     3 * ROW_BYTES + 7, 5 * ROW_BYTES])
@pytest.mark.parametrize("fill", ["random", "ff", "zero"])
def test_the_checksum_is_hdf5_s_across_whole_rows_of_words(tmp_path, n_bytes, fill):
    values = {"random": np.random.default_rng(n_bytes).integers(0, 256, n_bytes, dtype=np.uint8),
              "ff": np.full(n_bytes, 0xFF, dtype=np.uint8),  # sums that fold to 0xffff
              "zero": np.zeros(n_bytes, dtype=np.uint8)}[fill]
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ds = f.create_dataset("x", data=values, chunks=values.shape, fletcher32=True)
        _, stored = ds.id.read_direct_chunk((0,))
    assert bytes(checksum.chunk_bytes(values)) == stored


#: modules a command loads only where its path needs them
HEAVY = ("numpy", "h5py", "scipy", "numba", "llvmlite", "cupy", "cupyx", "pyvista", "vtkmodules",
         "trimesh", "dask", "distributed", "matplotlib", "yaml", "tqdm")

#: what ``python -c MODULES_AFTER MODULE ARGS...`` prints on stderr's last line at exit: the
#: heavy modules the command loaded (MODULE run as ``python -m MODULE ARGS``, or a script.py)
MODULES_AFTER = (
    "import atexit, json, runpy, sys; sys.path.append({repo!r}); heavy = {heavy!r}; "
    "atexit.register(lambda: print(json.dumps(sorted(m for m in heavy if m in sys.modules)), "
    "file=sys.stderr)); sys.argv = sys.argv[1:]; "
    "runpy.run_path(sys.argv[0], run_name='__main__') if sys.argv[0].endswith('.py') else "
    "runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)")

#: a scene of 10,368 particles (a frame's rows above the size written as whole chunks) with a
#: moving obstacle (its initial clearance is a signed distance of the NumPy backend's geometry)
GPU_SCENE = scene_text({
    "simulation.steps": 2, "simulation.dt": 0.002, "simulation.iterations": 1,
    "simulation.precision": None, "simulation.backend": None,
    "fluid.spacing": 0.025, "fluid.block.0.max": [0.9, 0.6, 0.3], "domain.max": [1.6, 0.9, 0.3],
    "obstacle": [{"type": "sphere", "center": [1.3, 0.3, 0.15], "radius": 0.1,
                  "motion": {"type": "rotate", "axis": [0.0, 1.0, 0.0],
                             "center": [1.2, 0.3, 0.15], "angular_velocity": 1.0}}],
    "output.fps": 250})


def loaded_modules(tmp_path, module: str, *args: str) -> set[str]:
    """The heavy modules ``python -m MODULE ARGS`` loads, run in a fresh interpreter in
    ``tmp_path``; the command must succeed."""
    from tests.conftest import REPO

    code = MODULES_AFTER.format(repo=str(REPO), heavy=HEAVY)
    done = subprocess.run([sys.executable, "-c", code, module, *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return set(json.loads(done.stderr.strip().splitlines()[-1]))


def test_pbf_version_loads_nothing_heavy(tmp_path):
    assert loaded_modules(tmp_path, "pbfcli.cli", "--version") == set()


def test_pbf_validate_loads_no_solver_or_gpu_library(tmp_path, small_scene_text_factory):
    (tmp_path / "s.toml").write_text(small_scene_text_factory())
    loaded = loaded_modules(tmp_path, "pbfcli.cli", "validate", "s.toml", "--set",
                            "simulation.backend=numpy")
    assert loaded.isdisjoint({"numba", "llvmlite", "scipy", "cupy", "cupyx", "pyvista",
                              "vtkmodules", "trimesh", "dask", "distributed", "matplotlib"})


def test_a_numpy_simulation_loads_no_compiler_and_no_gpu_library(tmp_path,
                                                                small_scene_text_factory):
    (tmp_path / "s.toml").write_text(small_scene_text_factory(steps=2))
    script = ("from pbfcli import Simulation, load_scene; "
              "sim = Simulation(load_scene('s.toml'), backend='numpy'); sim.advance(2)")
    (tmp_path / "numpy_run.py").write_text(script)
    loaded = loaded_modules(tmp_path, "numpy_run.py")
    assert "scipy" in loaded  # the reference's neighbour search
    assert loaded.isdisjoint({"numba", "llvmlite", "cupy", "cupyx", "h5py", "pyvista",
                              "vtkmodules", "dask", "matplotlib"})


@pytest.mark.skipif(shutil.which("g++") is None, reason="no g++ to build the kernels for the host")
def test_pbf_run_on_the_gpu_backend_loads_neither_numba_nor_scipy(tmp_path):
    (tmp_path / "g.toml").write_text(GPU_SCENE)
    loaded = loaded_modules(tmp_path, "tests.host_device", "run", "g.toml", "--backend", "gpu",
                            "-q", "-o", "g.h5")
    assert (tmp_path / "g.h5").is_file()
    assert {"numpy", "h5py"} <= loaded
    assert loaded.isdisjoint({"numba", "llvmlite", "scipy", "cupyx", "pyvista", "vtkmodules",
                              "trimesh", "dask", "matplotlib"})


def test_a_variant_s_source_is_the_same_text_in_every_process():
    """CuPy's RawModule takes the compiled module from its disk cache (CUPY_CACHE_DIR) where
    the source, options and compiler are those of an earlier compile: the text must not vary
    between processes (string hashing, set order)."""
    code = ("import hashlib; from pbfcli.backends.kernels import KernelVariant, all_variants, "
            "variant_source, NVRTC_OPTIONS; h = hashlib.sha256(repr(NVRTC_OPTIONS).encode()); "
            "[h.update(variant_source(v).encode()) for v in all_variants()[::7] + "
            "[KernelVariant(mesh=True, motion=True, chebyshev=True, warm_start=True, lanes=8)]]; "
            "print(h.hexdigest())")
    digests = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env={**os.environ, "PYTHONHASHSEED": seed}, check=True).stdout
               for seed in ("1", "2")}
    assert len(digests) == 1

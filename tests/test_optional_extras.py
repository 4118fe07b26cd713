"""The test suite without the optional extras: every test module still collects, and the tests
that need an extra skip one by one (pytest.importorskip), never the whole selection."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

#: the extras some tests use and a plain install lacks (render, export, GPU, CPU JIT, sweeps)
OPTIONAL = ("pyvista", "vtk", "vtkmodules", "trimesh", "dask", "distributed", "matplotlib",
            "pysplashsurf", "imageio", "imageio_ffmpeg", "cupy", "cupyx", "numba")

#: `python -c COLLECT NAMES TESTS`: collect TESTS with the modules NAMES unimportable
COLLECT = """
import sys
for name in sys.argv[1].split(","):
    sys.modules[name] = None  # import name: ImportError; find_spec(name): None
import pytest
sys.exit(pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", sys.argv[2]]))
"""


def test_the_suite_collects_without_the_optional_extras():
    proc = subprocess.run([sys.executable, "-c", COLLECT, ",".join(OPTIONAL), str(REPO / "tests")],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "error" not in proc.stdout.lower().split("\n")[-2], proc.stdout[-2000:]

"""Ctrl-C at any moment of `pbf`'s start, its imports included, ends with one line on stderr and
exit 130: never a traceback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import small_scene_text

SCRIPT = Path(sys.executable).parent / "pbf"
pytestmark = pytest.mark.skipif(not SCRIPT.exists(), reason="no installed `pbf` script")

#: a module that, imported, interrupts the process as Ctrl-C does, then is the real one
SHIM = """
import importlib, os, signal, sys
os.kill(os.getpid(), signal.SIGINT)
sys.path.remove(os.path.dirname(__file__))
del sys.modules[__name__]
sys.modules[__name__] = importlib.import_module(__name__)
"""


def _pbf(tmp_path, env=None):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=200))
    return subprocess.Popen([str(SCRIPT), "run", str(scene), "-q", "--backend", "numpy",
                             "-o", str(tmp_path / "out.h5"), "--overwrite"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


@pytest.mark.parametrize("module", ["click", "yaml", "numpy"])
def test_ctrl_c_while_pbf_imports_its_modules_is_one_line_and_exit_130(tmp_path, module):
    shims = tmp_path / "shims"
    shims.mkdir()
    (shims / f"{module}.py").write_text(SHIM)  # first on the path: imported instead
    proc = _pbf(tmp_path, env={"PYTHONPATH": str(shims)})
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("pbf: error: interrupted (SIGINT)"), err


def test_ctrl_c_right_after_start_is_never_a_traceback_of_pbf(tmp_path):
    for delay in (0, 0.02, 0.05, 0.1, 0.3, 1.0):
        proc = _pbf(tmp_path)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        if proc.returncode != 130 and str(SCRIPT) not in err:
            # Python's own start, before the script's first line (the site module): pbf cannot
            # act yet; the process ends by the signal or the interpreter's startup error
            assert "Traceback" not in err or "init_import_site" in err, err
            continue
        assert proc.returncode == 130, (delay, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, (delay, err)
        assert err.startswith("pbf: error: interrupted (SIGINT)"), (delay, err)

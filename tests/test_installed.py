"""What a user installs: the package's own files, and its three commands from an empty folder."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from pbfcli.examples import list_examples
from tests.conftest import REPO, installed_package


def _distribution():
    try:
        return metadata.distribution("pbfcli")
    except metadata.PackageNotFoundError:
        return None


def _editable(dist) -> bool:
    direct = dist.read_text("direct_url.json") if dist else None
    return bool(direct and json.loads(direct).get("dir_info", {}).get("editable"))


DIST = _distribution()
INSTALLED = DIST is not None and not _editable(DIST)
needs_install = pytest.mark.skipif(not INSTALLED, reason="pbfcli is not installed (or is "
                                   "editable): these check what `pip install .` ships")


@needs_install
def test_the_suite_runs_against_the_installed_package():
    assert installed_package(), "pbfcli was imported from the checkout, not the installed copy"


@needs_install
def test_every_example_and_kernel_of_the_checkout_ships():
    checkout = {p.name for p in (REPO / "configs").iterdir() if p.suffix in (".toml", ".yaml")}
    assert {p.name for p in list_examples().values()} == checkout
    sweeps = {p.name for p in (REPO / "configs" / "sweeps").glob("*.toml")}
    assert {p.name for p in list_examples("sweep").values()} == sweeps
    shipped = {Path(str(f)).name for f in DIST.files or []}
    kernels = {p.name for p in (REPO / "kernels").iterdir() if p.suffix in (".cu", ".cuh")}
    assert kernels <= shipped


def _pbf_command() -> Path:
    script = Path(sys.executable).parent / "pbf"
    if not script.exists():
        found = shutil.which("pbf")
        if found is None:
            pytest.skip("no `pbf` command installed")
        script = Path(found)
    return script


@needs_install
@pytest.mark.slow
def test_run_render_and_bench_from_an_empty_folder(tmp_path):
    """The README's promise: a real scene run, rendered and benched by the installed `pbf`."""
    pytest.importorskip("pyvista")
    pbf = str(_pbf_command())
    work = tmp_path / "empty"
    work.mkdir()

    def run(*args, timeout=300):
        proc = subprocess.run([pbf, *args], cwd=work, capture_output=True, text=True,
                              timeout=timeout)
        assert proc.returncode == 0, proc.stderr
        return proc

    ran = run("run", "dam_break", "-o", "out.h5", "-q", "--backend", "cpu",
              "--set", "fluid.spacing=0.05", "--set", "simulation.duration=0.4")
    assert "wrote 11 frames" in ran.stdout, ran.stdout
    info = json.loads(run("info", "out.h5", "--json").stdout)
    assert info["state"] == "complete" and info["frames"] == 11

    run("render", "out.h5", "-o", "out.mp4", "-q", "--size", "320x240")
    from imageio_ffmpeg import count_frames_and_secs

    count, _ = count_frames_and_secs(str(work / "out.mp4"))
    assert count == 11

    bench = run("bench", "--counts", "2k", "--steps", "5", "--backend", "cpu")
    row = next(line for line in bench.stdout.splitlines() if line.strip().startswith("2,0"))
    assert "cpu" in row and float(row.split()[1]) > 0
    assert sorted(p.name for p in work.iterdir()) == ["out.h5", "out.mp4"]


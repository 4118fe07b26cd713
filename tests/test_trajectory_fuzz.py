"""Damaged trajectories (byte flips, zeroed blocks, truncations of killed and complete files):
`pbf info`, `pbf run --resume`, the reader and `pbf render` end within a time limit, exit 0, 1 or
2, and never give a wrong frame as good. A small sample of scripts/fuzz_trajectories.py (run it
for more), and the fuzz's own judge shown to catch what is wrong."""

from __future__ import annotations

import importlib.util
import json
import random
import shutil
import subprocess
import sys

import h5py
import pytest

from pbfcli.info import trajectory_info
from tests.conftest import REPO

FILES = 40
SCRIPT = REPO / "scripts" / "fuzz_trajectories.py"


def test_damaged_trajectories_never_hang_crash_or_pass_as_good(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--files", str(FILES), "--kills", "3",
                           "--seed", "20261216", "--timeout", "30", "--render-every", str(FILES),
                           "--work", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    summary = proc.stdout.strip().splitlines()
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert any(f"{FILES} damaged files; hangs 0, crashes 0, silently wrong 0" in line
               for line in summary), proc.stdout[-2000:]


@pytest.fixture(scope="module")
def fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_trajectories", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up)
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def reference(fuzz, tmp_path_factory):
    work = tmp_path_factory.mktemp("judge")
    _, path, _ = fuzz.make_sources(work, 0, random.Random(1))
    return fuzz.Reference.load(path)


@pytest.mark.parametrize("change, found", [
    (None, None),
    (("VTKHDF/Points", 2 * 216), "frame 2 positions"),
    (("VTKHDF/PointData/density", 5 * 216 + 7), "frame 5 density"),
    (("VTKHDF/Steps/Values", 3), "times"),
    (("pbf/metrics/kinetic_energy", 4), "metric kinetic_energy"),
    (("VTKHDF/PointData/velocity", 3 * 216 + 5), "frame 3 velocity"),  # also the state's
])
def test_the_judge_finds_a_frame_that_reads_as_good_but_is_not_the_run_s(
        fuzz, reference, tmp_path, change, found):
    """A value rewritten through HDF5 (its checksum made anew: the file verifies) is exactly
    what the fuzz must count as silently wrong; an unchanged copy is not."""
    copy = tmp_path / "copy.h5"
    shutil.copy(reference.path, copy)
    if change:
        name, row = change
        with h5py.File(copy, "r+") as f:
            f[name][row] = f[name][row] * 2.0 + 1000.0
    wrong = fuzz.wrong_reads(copy, reference)
    assert (found in wrong) if found else wrong == [], wrong
    assert bool(fuzz.differing(copy, reference)) == (change is not None)
    # what `pbf info` reports of the copy, judged against the run: a rewritten metric is wrong
    claimed = json.dumps(trajectory_info(copy))
    assert bool(fuzz.wrong_info(claimed, reference)) == (found == "metric kinetic_energy")

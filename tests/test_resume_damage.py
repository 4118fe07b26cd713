"""``--resume`` of a killed run's file damaged in the ways of scripts/fuzz_trajectories.py and
tests/test_trajectory_repair.py: it either completes to the uninterrupted run's datasets, or is
refused (InputError, exit 2) with the file byte for byte as it was, never a failure while
writing that every later try repeats; and ``pbf info``'s "resumable", asked first, says which."""

from __future__ import annotations

import importlib.util
import random
import subprocess
import sys

import h5py
import pytest

from pbfcli import load_scene, run_scene
from pbfcli.errors import InputError, RunError
from pbfcli.info import trajectory_info
from tests.conftest import REPO, assert_same_datasets, small_scene_text

KEPT = 5  # complete frames of the killed runs (of 9)

#: `python -c KILLED_RUN FRAMES WHEN pbf ARGS...`: `pbf ARGS` ended as SIGKILL ends it (no
#: cleanup, HDF5's flags left set) once FRAMES frames are complete: "between" frames, or
#: "in-flight" (frame FRAMES's rows and saved state written and flushed, not counted)
KILLED_RUN = """
import os, sys
from pbfcli.trajectory import layout
frames, when = int(sys.argv[1]), sys.argv[2]
append, count = layout.append_frame, layout.count_frame
def append_or_die(file, frame, *args, **kwargs):
    if frame == frames and when == "between":
        os._exit(9)
    return append(file, frame, *args, **kwargs)
def count_or_die(file, frame, step):
    if frame == frames and when == "in-flight":
        os._exit(9)
    return count(file, frame, step)
layout.append_frame, layout.count_frame = append_or_die, count_or_die
from pbfcli.cli import main
main(sys.argv[3:], prog_name="pbf")
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(scene, the uninterrupted run's file, {when: the file of a run killed then})."""
    folder = tmp_path_factory.mktemp("killed")
    scene = folder / "scene.toml"
    scene.write_text(small_scene_text(steps=16).replace('backend = "cpu"', 'backend = "numpy"'))
    reference = folder / "reference.h5"
    run_scene(load_scene(scene), reference)
    killed = {}
    for when in ("between", "in-flight"):
        killed[when] = folder / f"{when}.h5"
        proc = subprocess.run([sys.executable, "-c", KILLED_RUN, str(KEPT), when, "run",
                               str(scene), "-o", str(killed[when]), "-q"],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 9, proc.stderr
    return scene, reference, killed


def _fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_damage", REPO / "scripts" /
                                                  "fuzz_trajectories.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(spec.name, None)
    return module


def _chunk(path, name: str, index: int) -> tuple[int, int]:
    """(byte offset, size) of chunk ``index`` of dataset ``name``."""
    with h5py.File(path, "r", swmr=True) as f:
        info = f[name].id.get_chunk_info(index)
        return info.byte_offset, info.size


def _header(path, name: str) -> int:
    """The byte offset of object ``name``'s header."""
    with h5py.File(path, "r", swmr=True) as f:
        return h5py.h5o.get_info(f[name].id).addr


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]


def _zero(data: bytes, at: int, size: int) -> bytes:
    return data[:at] + bytes(len(data[at:at + size])) + data[at + size:]


def damages(path, rng: random.Random) -> list[tuple[str, bytes]]:
    """(what, damaged bytes) of the file at ``path``: aimed at its last frames, its first, its
    metadata, and the fuzz's own random flips, zeroed blocks and truncations."""
    data = path.read_bytes()
    last, _ = _chunk(path, "VTKHDF/Points", KEPT - 1)
    velocity, _ = _chunk(path, "VTKHDF/PointData/velocity", KEPT - 1)
    first, _ = _chunk(path, "VTKHDF/Points", 1)
    marker = _header(path, "pbf/frames_complete")  # read back fine, refused to a writer
    cases = [("intact", data),
             ("a byte of the last frame's points flipped", _flip(data, last + 100)),
             ("4 KiB of the last frame zeroed", _zero(data, last, 4096)),
             ("the last 8 KiB zeroed", _zero(data, len(data) - 8192, 8192)),
             ("the last 16 KiB zeroed", _zero(data, len(data) - 16384, 16384)),
             ("cut inside the last frame", data[:velocity + 64]),
             ("cut before the last frame", data[:last]),
             ("a byte of frame 1's points flipped", _flip(data, first + 100)),
             ("a byte of the frame count's object header flipped", _flip(data, marker + 48)),
             ("the superblock zeroed", _zero(data, 0, 64))]
    fuzz = _fuzz()
    for _ in range(4):
        damaged, what = fuzz.damage(data, rng)
        cases.append((what, damaged))
    return cases


def resume(scene, path) -> tuple[int, list[str]]:
    """(exit status `pbf run --resume` gives: 0, 1 or 2; its warnings)."""
    said = []
    try:
        run_scene(load_scene(scene), path, resume=True, on_warning=said.append)
    except InputError:
        return 2, said
    except RunError:
        return 1, said
    return 0, said


@pytest.mark.parametrize("when", ["between", "in-flight"])
def test_a_damaged_killed_file_is_resumed_whole_or_refused_untouched(runs, tmp_path, when):
    scene, reference, killed = runs
    outcomes = []
    for i, (what, data) in enumerate(damages(killed[when], random.Random(len(when)))):
        path = tmp_path / f"damaged{i}.h5"
        path.write_bytes(data)
        try:
            info = trajectory_info(path)
        except InputError:
            info = {"resumable": False, "state": "unreadable"}
        status, said = resume(scene, path)
        case = f"{what}: info {info['state']}, resumable {info['resumable']}; --resume {status}"
        assert status in (0, 2), case  # a failure while writing would repeat on every try
        if status == 0:
            assert_same_datasets(reference, path)
            afresh = info.get("frames") == 0 or any("starting afresh" in line for line in said)
            assert info["resumable"] or afresh, case  # continued as info said, or started over
        else:
            assert path.read_bytes() == data, case  # refused: not one byte changed
            assert not info["resumable"], case
            assert resume(scene, path)[0] == 2, case  # and refused again, the same way
        outcomes.append(status)
    assert 0 in outcomes and 2 in outcomes, outcomes

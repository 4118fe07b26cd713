"""Never silently wrong: damage in a frame or in the saved state is found (checksums, and the
state checked against the frame it belongs to), `pbf info` names the first damaged frame, and
`--resume` continues only from a state that verifies, cutting back one frame or refusing with
the file left byte for byte as it was."""

from __future__ import annotations

import hashlib

import h5py
import numpy as np
import pytest

from pbfcli import Trajectory, loads_scene, run_scene
from pbfcli.errors import InputError
from pbfcli.info import trajectory_info
from pbfcli.trajectory import layout
from tests.conftest import assert_one_line_error, assert_same_datasets, small_scene_text

STEPS = 10  # 6 frames


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    run_scene(loads_scene(small_scene_text(steps=STEPS)), out)
    return out


@pytest.fixture
def copy(reference, tmp_path):
    out = tmp_path / "copy.h5"
    out.write_bytes(reference.read_bytes())
    return out


def interrupted(path):
    """Mark a complete file interrupted (as a run stopped by SIGTERM leaves it)."""
    with h5py.File(path, "r+") as f:
        f["pbf"].attrs.modify("status", layout.fixed_text("interrupted", layout.STATUS_LEN))


def flip_chunk_bit(path, dataset: str, row: int, byte: int = 100):
    """Flip one bit inside the stored chunk holding ``row`` of ``dataset`` (its checksum stays)."""
    with h5py.File(path, "r") as f:
        ds = f[dataset]
        info = ds.id.get_chunk_info_by_coord((row - row % ds.chunks[0],) + (0,) * (ds.ndim - 1))
    data = bytearray(path.read_bytes())
    data[info.byte_offset + byte] ^= 0x10
    path.write_bytes(bytes(data))


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resume(cli, path):
    return cli("run", "--resume", path.parent / "scene.toml", "-o", path, "-q")


@pytest.fixture
def scene_file(tmp_path):
    (tmp_path / "scene.toml").write_text(small_scene_text(steps=STEPS))


def test_a_flipped_bit_in_a_frame_is_named_by_info_and_refused_by_the_reader(cli, copy):
    flip_chunk_bit(copy, "VTKHDF/Points", 3 * 216)
    result = cli("info", copy)
    err = assert_one_line_error(result, "frame 3", "/VTKHDF/Points", "checksum", code=2)
    assert "3 of 6 frames verify" in err
    assert "verified     3 of 6 frames; damaged:" in result.stdout
    info = trajectory_info(copy)
    assert info["frames_verified"] == 3 and "frame 3" in info["damaged"]
    with Trajectory(copy) as traj:
        for k in (0, 1, 2, 4, 5):
            traj.positions(k)  # the others read
        with pytest.raises(InputError, match="damaged"):
            traj.positions(3)


def saving_scene_text() -> str:
    """The small scene with its domain off the world origin and no velocity field: its resume
    slots hold both positions and velocities (the frame's rows hold neither exactly)."""
    text = small_scene_text(steps=STEPS)
    text = text.replace("[domain]\n", "[domain]\nmin = [-0.1, 0.0, 0.0]\n")
    return text.replace("fps = 125", 'fps = 125\nfields = ["position", "density"]')


@pytest.fixture(scope="module")
def saving_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("saving") / "ref.h5"
    run_scene(loads_scene(saving_scene_text()), out)
    return out


@pytest.fixture
def saving_copy(saving_reference, tmp_path):
    out = tmp_path / "copy.h5"
    out.write_bytes(saving_reference.read_bytes())
    (tmp_path / "scene.toml").write_text(saving_scene_text())
    return out


def test_a_frame_that_holds_its_state_saves_no_second_copy_of_it(reference, saving_reference):
    with h5py.File(reference) as f:
        assert layout.state_parts_saved(f) == () and len(f["pbf/resume"]) == 0
    with h5py.File(saving_reference) as f:
        assert layout.state_parts_saved(f) == ("positions", "velocities")
        assert sorted(f["pbf/resume"]) == ["positions_0", "positions_1", "velocities_0",
                                           "velocities_1"]
    for path in (reference, saving_reference):  # either way the state is the last frame's
        with Trajectory(path) as traj:
            step, x, v = traj.resume_state()
            assert step == STEPS and x.shape == v.shape == (traj.n_particles, 3)
            np.testing.assert_array_equal(x + traj.origin, traj.positions(traj.n_frames - 1))


@pytest.mark.parametrize("part, damage", [("positions", "rewritten"), ("velocities", "flipped")])
def test_a_damaged_saved_state_is_not_continued_but_cut_back_one_frame(
        cli, saving_copy, saving_reference, part, damage):
    interrupted(saving_copy)
    name = f"pbf/resume/{part}_1"  # the last frame's state (slot 5 % 2)
    if damage == "flipped":  # its checksum fails
        flip_chunk_bit(saving_copy, name, 0)
    else:  # rewritten through HDF5, checksum and all: it is not the frame's points
        with h5py.File(saving_copy, "r+") as f:
            f[name][3, 0] = f[name][3, 0] + 1.0
    result = resume(cli, saving_copy)
    assert result.exit_code == 0, result.output
    assert f"saved state of frame 5" in result.stderr or f"saved {part} of frame 5" in \
        result.stderr, result.stderr
    assert "continuing from frame 4" in result.stderr, result.stderr
    assert_same_datasets(saving_reference, saving_copy)


def test_a_damaged_last_frame_is_written_again_from_the_state_before_it(cli, copy, reference,
                                                                       scene_file):
    interrupted(copy)
    flip_chunk_bit(copy, "VTKHDF/PointData/velocity", 5 * 216)
    result = resume(cli, copy)
    assert result.exit_code == 0, result.output
    assert "frame 5" in result.stderr and "continuing from frame 4" in result.stderr
    assert_same_datasets(reference, copy)


def _cut_points(path, frames):
    with h5py.File(path, "r+") as f:
        f["VTKHDF/Points"].resize(frames * 216, axis=0)


@pytest.mark.parametrize("damage, named", [("points cut to 3 frames", "more than its 3 frames"),
                                           ("a NaN time", "time of frame 2"),
                                           ("a damaged middle frame", "frame 2")])
def test_a_resume_that_would_build_on_damage_is_refused_and_the_file_left_as_it_was(
        cli, copy, scene_file, damage, named):
    interrupted(copy)
    if damage == "points cut to 3 frames":  # the saved states are of frames 4 and 5, not 2
        _cut_points(copy, 3)
    elif damage == "a NaN time":
        with h5py.File(copy, "r+") as f:
            f["pbf/metrics/time"][2] = np.nan
    else:
        flip_chunk_bit(copy, "VTKHDF/PointData/density", 2 * 216, byte=40)
    before = sha(copy)
    assert_one_line_error(resume(cli, copy), "damaged", named, code=2)
    assert sha(copy) == before
    info = cli("info", copy)
    assert info.exit_code in (0, 2) and "resumable" not in info.stdout, info.output


def test_a_nan_time_is_damage_that_info_names(cli, copy):
    with h5py.File(copy, "r+") as f:
        f["pbf/metrics/time"][4] = np.nan
    assert_one_line_error(cli("info", copy), "time of frame 4", code=2)


#: what h5py raises where HDF5 finds the file's own structure damaged while it writes: no errno
DAMAGED_WRITE = OSError("Can't synchronously write data (incorrect metadata checksum after all "
                        "read attempts)")


def test_a_frame_write_that_meets_damage_names_it_not_a_full_disk(cli, tmp_path, monkeypatch):
    (tmp_path / "scene.toml").write_text(small_scene_text(steps=STEPS))
    real_put = layout.put_rows

    def put_rows(dataset, start, rows):  # frame 3's points meet a damaged chunk index
        if dataset.name == "/VTKHDF/Points" and start == 3 * 216:
            raise DAMAGED_WRITE
        return real_put(dataset, start, rows)

    monkeypatch.setattr(layout, "put_rows", put_rows)
    out = tmp_path / "out.h5"
    err = assert_one_line_error(cli("run", tmp_path / "scene.toml", "-o", out, "-q"),
                                "writing frame 3", "incorrect metadata checksum",
                                "structure for /VTKHDF/Points is damaged", code=1)
    assert "disk" not in err
    with Trajectory(out) as traj:
        assert traj.n_frames == 3 and traj.status == "interrupted"


def test_a_resume_whose_reopen_meets_damage_names_it_not_a_full_disk(cli, copy, scene_file,
                                                                    monkeypatch):
    interrupted(copy)
    real_modify = h5py.AttributeManager.modify

    def modify(attrs, name, value):  # the run's own attributes do not write
        if name == "status":
            raise KeyError("Unable to synchronously modify attribute (bad object header "
                           "version number)")
        return real_modify(attrs, name, value)

    monkeypatch.setattr(h5py.AttributeManager, "modify", modify)
    err = assert_one_line_error(resume(cli, copy), "reopening", "bad object header",
                                "structure for /pbf (its attributes) is damaged",
                                "complete frames are kept", code=1)
    assert "disk" not in err
    monkeypatch.undo()
    with Trajectory(copy) as traj:  # and its frames are kept
        assert traj.n_frames == 6


def mark_open_for_writing(path):
    """Set the superblock's "open for (SWMR) write" flags, as a killed writer leaves them."""
    from pbfcli.trajectory import lookup3

    data = bytearray(path.read_bytes())
    size = data[9]
    end = 12 + 4 * size
    data[11] = 5
    data[end:end + 4] = lookup3(bytes(data[:end])).to_bytes(4, "little")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("left_by", ["an interrupted run", "a killed run"])
def test_a_reader_that_has_the_file_open_does_not_stop_its_resume(cli, copy, reference,
                                                                  scene_file, left_by):
    import subprocess
    import sys

    interrupted(copy)
    with h5py.File(copy, "r+") as f:  # frame 5 was in flight: the resume writes it again
        layout.set_frame_count(f, 5)
    if left_by == "a killed run":
        mark_open_for_writing(copy)
    reader = subprocess.Popen(  # holds the file open (and so HDF5's shared lock on it)
        [sys.executable, "-c", "import sys; from pbfcli import Trajectory; "
         "t = Trajectory(sys.argv[1]); print(t.n_frames, flush=True); sys.stdin.read()",
         str(copy)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "5"
        result = resume(cli, copy)
        assert result.exit_code == 0, result.output
    finally:
        reader.communicate("", timeout=60)
    assert reader.returncode == 0
    assert_same_datasets(reference, copy)


def test_a_resume_leaves_alone_a_file_another_program_has_open_for_writing(copy):
    import fcntl
    import os
    from types import SimpleNamespace

    from pbfcli.trajectory import TrajectoryWriter

    interrupted(copy)
    before = sha(copy)
    fd = os.open(copy, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as HDF5 locks a file it opens for (plain) writing
    try:
        with pytest.raises(InputError, match="open for writing in another program"):
            TrajectoryWriter.reopen(copy, 6, scene=loads_scene(small_scene_text(steps=STEPS)),
                                    params=SimpleNamespace(precision="float64",
                                                           origin=(0.0, 0.0, 0.0),
                                                           solver=None),
                                    n_particles=216, backend="cpu", device="cpu")
    finally:
        os.close(fd)
    assert sha(copy) == before


def zero_bytes(path, start: int, count: int):
    data = bytearray(path.read_bytes())
    data[start:start + count] = bytes(count)
    path.write_bytes(bytes(data))


def test_a_zeroed_global_heap_that_makes_hdf5_loop_is_damage_not_a_hang(copy):
    """The attributes' variable-length strings live in HDF5's global heap, which no checksum
    covers; zeroed, HDF5 loops reading them where no signal reaches Python. The reader checks
    in a child, killed once it stalls (here after 2 s)."""
    import subprocess
    import sys

    heap = copy.read_bytes().find(b"GCOL")
    assert heap > 0
    zero_bytes(copy, heap + 16, 64)  # its first objects
    code = ("import sys; from pbfcli import Trajectory; from pbfcli.errors import InputError; "
            "from pbfcli.trajectory import repair; repair.STALL_SECONDS = 2\n"
            "try:\n    Trajectory(sys.argv[1])\nexcept InputError as exc:\n    print(exc)")
    done = subprocess.run([sys.executable, "-c", code, str(copy)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and "damaged pbf trajectory" in done.stdout, done


def test_a_zeroed_saved_state_is_refused_by_the_reader(saving_copy):
    copy = saving_copy
    with h5py.File(copy, "r") as f:  # the last frame's (5) slot: zeros, checksum and all
        info = f["pbf/resume/positions_1"].id.get_chunk_info(0)
    zero_bytes(copy, info.byte_offset, info.size)
    with Trajectory(copy) as traj:
        with pytest.raises(InputError, match="saved positions of frame 5"):
            traj.resume_state()
        traj.resume_state(4)  # the other slot reads

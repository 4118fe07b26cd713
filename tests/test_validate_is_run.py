"""`pbf validate` makes every check `pbf run` makes before its first step: a scene (with the same
options) that run refuses before simulating, validate refuses with the same line and exit code;
one that validate accepts, run starts."""

from __future__ import annotations

import pytest

from tests.conftest import GPU_OK, assert_one_line_error, small_scene_text
from tests.test_bad_input import snapshot

SCENE = small_scene_text(steps=4)
EMITTER = """
[[emitter]]
center = [0.45, 0.5, 0.15]
direction = [0.0, -1.0, 0.0]
radius = 0.05
speed = 1.0
"""

# (id, extra scene text, options after SCENE, words the one line holds)
REFUSED = [
    ("output-path-escapes", '\npath = "../escape.h5"\n', [], ["output.path", "'..'"]),
    ("output-path-absolute", '\npath = "/tmp/abs.h5"\n', [], ["output.path", "absolute"]),
    ("grid-too-large", "", ["--set", "domain.max=[1e30,1e30,1e30]", "--backend", "cpu"],
     ["cells", "2^62"]),
    ("not-an-hdf5-suffix", "", ["-o", "out.txt"], ["'.txt'", ".h5"]),
    ("no-suffix", "", ["-o", "out"], ["no suffix"]),
    ("folder-missing", "", ["-o", "no/such/out.h5"], ["does not exist"]),
    ("output-exists", "", ["-o", "exists.h5"], ["exists", "--overwrite"]),
    ("resume-and-overwrite", "", ["--resume", "--overwrite"], ["exclude each other"]),
    ("obstacle-covers-the-fluid", "", ["--set", "obstacle.0.type=box",
                                       "--set", "obstacle.0.min=[0,0,0]",
                                       "--set", "obstacle.0.max=[0.6,0.6,0.3]"],
     ["obstacle[0]", "all the fluid"]),
    ("capacity-below-the-fluid", EMITTER, ["--set", "simulation.capacity=5"],
     ["simulation.capacity", "initial"]),
    ("too-many-particles", "", ["--set", "fluid.spacing=0.0001"], ["GiB", "available"]),
    *([] if GPU_OK else [("no-gpu", "", ["--backend", "gpu"], ["backend = 'gpu'"])]),
]


@pytest.mark.parametrize("extra, options, needles", [r[1:] for r in REFUSED],
                         ids=[r[0] for r in REFUSED])
def test_what_run_refuses_before_its_first_step_validate_refuses_alike(
        cli, tmp_path, monkeypatch, extra, options, needles):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    scene = work / "scene.toml"
    scene.write_text(SCENE + extra)
    (work / "exists.h5").write_bytes(b"precious")
    before = snapshot(work)
    ran = assert_one_line_error(cli("run", scene, "-q", *options), *needles, code=2)
    checked = assert_one_line_error(cli("validate", scene, *options), *needles, code=2)
    assert checked == ran
    assert snapshot(work) == before  # neither wrote anything
    assert not (tmp_path / "escape.h5").exists()


def test_a_resume_run_refuses_validate_refuses_alike(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    assert cli("run", scene, "-o", "out.h5", "-q").exit_code == 0
    other = ["-o", "out.h5", "--resume", "--set", "simulation.iterations=2"]
    ran = assert_one_line_error(cli("run", scene, "-q", *other), "different scene", code=2)
    assert assert_one_line_error(cli("validate", scene, *other), code=2) == ran
    complete = cli("validate", scene, "-o", "out.h5", "--resume")  # run would say: complete
    assert complete.exit_code == 0, complete.output


def test_validate_counts_the_particles_run_writes_and_says_its_warnings(cli, tmp_path,
                                                                       monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE.replace("fps = 125", "fps = 60"))  # not a whole number of steps
    checked = cli("validate", scene)
    assert checked.exit_code == 0, checked.output
    ran = cli("run", scene, "-q")
    assert ran.exit_code == 0, ran.output
    count = checked.stdout.split("valid (")[1].split(" particle")[0]
    assert f"of {count} particles" in ran.stdout
    warning = "pbf: warning: output.fps = 60 is not a whole number of steps"
    assert warning in checked.stderr and warning in ran.stderr

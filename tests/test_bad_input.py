"""Every bad input: one line on stderr naming key, value and what is allowed; exit 2; no trace;
nothing written."""

import os
from pathlib import Path

import pytest

from tests.conftest import CONFIGS, assert_one_line_error, small_scene_text

DAM = CONFIGS / "dam_break.toml"


def snapshot(folder: Path) -> dict[str, tuple[int, float]]:
    return {str(p): (p.stat().st_size, p.stat().st_mtime) for p in folder.rglob("*")}


def check_refused(cli, tmp_path, args, *needles, code=2):
    before = snapshot(tmp_path)
    assert_one_line_error(cli(*args), *needles, code=code)
    assert snapshot(tmp_path) == before


def run_args(tmp_path, scene=DAM, *sets, extra=()):
    args = ["run", scene, "-o", tmp_path / "out.h5", "-q", *extra]
    for s in sets:
        args += ["--set", s]
    return args


@pytest.mark.parametrize("override, needles", [
    ("fluid.spcing=0.05", ["fluid.spcing", "did you mean 'fluid.spacing'"]),
    ("simulation.iterations=four", ["simulation.iterations", "'four'", "integer"]),
    ("simulation.iterations=2.5", ["simulation.iterations", "2.5", "integer"]),
    ("fluid.spacing=0", ["fluid.spacing", "0", "> 0"]),
    ("fluid.spacing=-0.1", ["fluid.spacing", "-0.1", "> 0"]),
    ("simulation.dt=0", ["simulation.dt", "> 0"]),
    ("simulation.dt=-1e-3", ["simulation.dt", "> 0"]),
    ("simulation.iterations=-1", ["simulation.iterations", "-1", ">= 0"]),
    ("simulation.precision=float16", ["simulation.precision", "float16", "'float32'"]),
    ("fluid.block.0.max=[2.0, 0.5, 0.3]", ["fluid.block[0].max", "inside the domain"]),
    ("fluid.block.0.min=[1, 2]", ["fluid.block[0].min", "3 finite numbers"]),
    ("domain.max=[0.5, 0.5]", ["domain.max", "3 finite numbers"]),
    ("fluid.spacing=0.0002", ["fluid.spacing", "GiB", "available"]),
])
def test_bad_values_are_refused(cli, tmp_path, override, needles):
    check_refused(cli, tmp_path, run_args(tmp_path, DAM, override), *needles)
    check_refused(cli, tmp_path, ["validate", DAM, "--set", override], *needles)


def test_obstacle_that_swallows_all_fluid(cli, tmp_path):
    sets = ["obstacle.0.type=box", "obstacle.0.min=[0,0,0]", "obstacle.0.max=[0.5,0.7,0.3]"]
    check_refused(cli, tmp_path, run_args(tmp_path, DAM, *sets), "obstacle[0]", "all the fluid")


def test_missing_and_unreadable_scene(cli, tmp_path):
    check_refused(cli, tmp_path, run_args(tmp_path, tmp_path / "nope.toml"), "does not exist")
    check_refused(cli, tmp_path, run_args(tmp_path, tmp_path), "folder")
    bad = tmp_path / "scene.txt"
    bad.write_text("x = 1")
    check_refused(cli, tmp_path, run_args(tmp_path, bad), "suffix", ".toml")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    check_refused(cli, tmp_path, run_args(tmp_path, binary), "binary.toml")


def test_malformed_toml_and_yaml_name_the_line(cli, tmp_path):
    toml = tmp_path / "bad.toml"
    toml.write_text("[simulation]\ndt = 0.004\niterations = = 4\n")
    check_refused(cli, tmp_path, run_args(tmp_path, toml), "malformed TOML", "line 3")
    yml = tmp_path / "bad.yaml"
    yml.write_text("simulation:\n  dt: 0.004\n  iterations: [4\nfluid:\n")
    check_refused(cli, tmp_path, run_args(tmp_path, yml), "malformed YAML", "line")


def test_output_folder_missing_or_not_writable(cli, tmp_path):
    check_refused(cli, tmp_path, ["run", DAM, "-o", tmp_path / "no" / "out.h5", "-q"],
                  "does not exist")
    if Path("/proc").is_dir():  # writable for nobody, root included
        check_refused(cli, tmp_path, ["run", DAM, "-o", "/proc/out.h5", "-q"], "not writable")
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        check_refused(cli, tmp_path, ["run", DAM, "-o", locked / "out.h5", "-q"], "not writable")


def test_existing_output_needs_overwrite(cli, tmp_path):
    out = tmp_path / "out.h5"
    out.write_bytes(b"precious")
    check_refused(cli, tmp_path, run_args(tmp_path, DAM), "exists", "--overwrite")
    assert out.read_bytes() == b"precious"


def test_unknown_section_and_bad_set_syntax(cli, tmp_path):
    check_refused(cli, tmp_path, run_args(tmp_path, DAM, "physic.gravity=[0,0,0]"),
                  "physic", "did you mean 'physics'")
    check_refused(cli, tmp_path, run_args(tmp_path, DAM, "fluid.spacing"), "KEY=VALUE")


def test_good_scene_from_text_still_runs(cli, tmp_path):
    scene = tmp_path / "ok.toml"
    scene.write_text(small_scene_text(steps=2))
    result = cli("run", scene, "-o", tmp_path / "ok.h5", "-q")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "ok.h5").exists()


@pytest.mark.parametrize("command", ["validate", "run", "sweep"])
def test_a_hostile_scene_file_is_refused_before_any_toml_parser_runs(cli, tmp_path,
                                                                    monkeypatch, command):
    import pbfcli.scene
    import pbfcli.sweep

    class NoParser:
        TOMLDecodeError = ValueError

        @staticmethod
        def loads(text):
            raise AssertionError("a TOML parser ran on a hostile file")

    monkeypatch.setattr(pbfcli.scene, "tomllib", NoParser)
    monkeypatch.setattr(pbfcli.sweep, "tomllib", NoParser)
    monkeypatch.chdir(tmp_path)
    hostile = tmp_path / "hostile.toml"
    for text in ("a" + ".a" * 40_000 + " = 1\n", "[" + "a." * 100_000 + "a]\n"):
        hostile.write_text(text)
        check_refused(cli, tmp_path, [command, hostile], "hostile.toml", "line 1",
                      "dotted parts")

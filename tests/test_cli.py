"""The CLI's own promises: shipped examples by name, sweep files validated, missing extras named,
--debug anywhere, one-line errors."""

from __future__ import annotations

import sys

import pytest

from pbfcli.examples import list_examples
from tests.conftest import CONFIGS, assert_one_line_error, small_scene_text


def test_examples_lists_every_shipped_scene_and_prints_one(cli):
    listed = cli("examples")
    assert listed.exit_code == 0
    for name in list_examples():
        assert f"  {name} " in listed.output
    assert "16,000 particles" in listed.output  # the dam break as shipped
    text = cli("examples", "resting_tank")
    assert text.exit_code == 0
    assert text.output == (CONFIGS / "resting_tank.toml").read_text()
    assert_one_line_error(cli("examples", "no_such"), "not a shipped example", code=2)


def test_a_shipped_scene_runs_by_name_from_any_folder(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = cli("run", "dam_break", "-q", "--backend", "cpu", "--set", "fluid.spacing=0.06",
                 "--set", "simulation.steps=20")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "dam_break.h5").exists()  # the scene's output.path, in this folder
    assert_one_line_error(cli("run", "dam_brake"), "does not exist", "dam_break", code=2)


@pytest.mark.parametrize("sweep", sorted(list_examples("sweep").values()), ids=lambda p: p.stem)
def test_validate_accepts_the_shipped_sweep_files(cli, sweep):
    result = cli("validate", sweep)
    assert result.exit_code == 0, result.output
    assert "valid sweep (8 variants" in result.output


def test_validate_names_the_bad_variant_of_a_sweep(cli, tmp_path):
    sweep = tmp_path / "bad.toml"
    sweep.write_text(f'scene = "{CONFIGS / "dam_break.toml"}"\n'
                     '[grid]\n"simulation.substeps" = [1, 0]\n')
    assert_one_line_error(cli("validate", sweep), "simulation.substeps = 0", code=2)


def test_a_yaml_key_given_twice_is_refused(cli, tmp_path):
    scene = tmp_path / "twice.yaml"
    scene.write_text("simulation:\n  dt: 0.004\n  dt: 0.002\ndomain:\n  max: [1, 1, 1]\n")
    assert_one_line_error(cli("validate", scene), "duplicate key 'dt'", "line 3", code=2)


def test_debug_after_the_subcommand_shows_the_traceback(cli, tmp_path):
    result = cli("validate", tmp_path / "missing.toml", "--debug")
    assert result.exit_code == 2
    assert "Traceback" in result.stderr and "does not exist" in result.stderr


@pytest.mark.parametrize("module, command", [
    ("distributed", ["sweep", "dam_break", "-q"]),
    ("matplotlib", ["sweep", "dam_break", "-q"]),
])
def test_a_missing_extra_is_exit_2_with_the_line_that_installs_it(cli, tmp_path, monkeypatch,
                                                                    module, command):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, module, None)  # import raises ModuleNotFoundError
    if module == "matplotlib":  # reached only after the variants ran: fail at once instead
        import pbfcli.sweep
        monkeypatch.setattr(pbfcli.sweep, "run_sweep",
                            lambda *a, **k: pbfcli.sweep.pareto_plot([{"status": "ok"}], None))
    assert_one_line_error(cli(*command), f"needs {module}", "pip install 'pbfcli[dist]'",
                          code=2)


def test_resuming_a_complete_file_says_it_is_complete(cli, tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=4))
    out = tmp_path / "out.h5"
    assert cli("run", scene, "-o", out, "-q").exit_code == 0
    again = cli("run", scene, "-o", out, "-q", "--resume")
    assert again.exit_code == 0
    assert "already complete (3 frames" in again.output and "wrote" not in again.output


def test_info_prints_density_errors_in_percent(cli, tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=4))
    out = tmp_path / "out.h5"
    assert cli("run", scene, "-o", out, "-q").exit_code == 0
    line = next(x for x in cli("info", out).output.splitlines() if "avg_density_error" in x)
    assert line.count(" %") == 4


def test_a_scene_cannot_write_through_a_link_out_of_the_folder(cli, tmp_path, monkeypatch):
    here, away = tmp_path / "here", tmp_path / "away"
    here.mkdir(), away.mkdir()
    (here / "out").symlink_to(away)
    monkeypatch.chdir(here)
    scene = here / "block.toml"
    scene.write_text(small_scene_text(steps=2) + 'path = "out/run.h5"\n')
    assert_one_line_error(cli("run", scene, "-q"), "output.path", "no link out of it", code=2)
    assert not list(away.iterdir())


def test_overwrite_never_replaces_the_file_a_link_points_to(cli, tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=2))
    target = tmp_path / "precious.h5"
    target.write_bytes(b"keep me")
    (tmp_path / "link.h5").symlink_to(target)
    result = cli("run", scene, "-o", tmp_path / "link.h5", "--overwrite", "-q")
    assert_one_line_error(result, "symbolic link", code=2)
    assert target.read_bytes() == b"keep me"


def test_a_nul_byte_in_a_path_is_refused(cli, tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=2) + 'path = "a\\u0000b.h5"\n')
    assert_one_line_error(cli("run", scene, "-q"), "NUL", code=2)


def test_a_sweep_file_cannot_send_its_results_elsewhere(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sweep = tmp_path / "far.toml"
    sweep.write_text(f'scene = "{CONFIGS / "dam_break.toml"}"\n[grid]\n'
                     f'"simulation.iterations" = [1]\n[output]\nfolder = "{tmp_path.parent}"\n')
    assert_one_line_error(cli("validate", sweep), "output.folder", "current folder", code=2)


def test_info_escapes_the_file_s_text_and_quotes_the_command(cli, tmp_path):
    import h5py

    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=4))
    out = tmp_path / "out.h5"
    assert cli("run", scene, "-o", out, "-q").exit_code == 0
    with h5py.File(out, "r+") as f:  # as a hostile file would hold them
        f["pbf"].attrs["scene_source"] = "x; rm -rf ~ \x1b[31m"
        f["pbf"].attrs["status"] = "interrupted"
    text = cli("info", out).output
    assert "\x1b" not in text and "\\x1b[31m" in text
    line = next(x for x in text.splitlines() if "resumable:" in x)
    assert "'x; rm -rf ~ \\x1b[31m'" in line


def test_bench_end_to_end_times_pbf_runs_own_path(cli, tmp_path):
    import json

    result = cli("bench", "--counts", "1k", "--steps", "10", "--backend", "cpu", "--end-to-end",
                 "--json", tmp_path / "rows.json")
    assert result.exit_code == 0, result.output
    assert "run ms/step" in result.output.splitlines()[0]
    (row,) = json.loads((tmp_path / "rows.json").read_text())
    assert row["end_to_end_ms"] > 0 and row["ms_per_step"] > 0


def test_every_warning_is_one_pbf_warning_line_on_stderr_and_q_prints_nothing_else(cli,
                                                                                  tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=4))
    result = cli("run", scene, "-o", tmp_path / "out.h5", "-q",
                 "--set", "simulation.density_error_warning=0")  # any error warns after
    assert result.exit_code == 0, result.output
    assert "warning:" not in result.stdout and result.stdout.startswith("wrote 3 frames")
    assert "1 threads" not in result.stdout
    (line,) = result.stderr.splitlines()  # -q: no backend line, no progress bar
    assert line.startswith("pbf: warning: the average density error over the run was")
    loud = cli("run", scene, "-o", tmp_path / "out.h5", "--overwrite")
    assert "numpy backend" in loud.stderr or "cpu backend" in loud.stderr


@pytest.mark.parametrize("args, needles", [
    (["run", "block.toml", "--steps", "0"], ["No such option '--steps'", "Did you mean"]),
    (["run", "block.toml", "--overwrit"], ["Did you mean '--overwrite'?"]),
    (["run", "block.toml", "--backend", "foo"], ["--backend", "'foo'", "'numpy'"]),
    (["run", "block.toml", "--zzz"], ["No such option '--zzz'", "pbf run --help"]),
    (["run"], ["Missing argument 'SCENE'"]),
    (["bench", "--steps", "0"], ["--steps", "0 is not in the range"]),
    (["bench", "--json", "."], ["--json", "is a directory"]),
    (["nosuchcommand"], ["No such command"]),
])
def test_click_s_usage_errors_are_one_line_and_exit_2(cli, tmp_path, monkeypatch, args,
                                                      needles):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "block.toml").write_text(small_scene_text(steps=2))
    err = assert_one_line_error(cli(*args), *needles, code=2)
    assert err.startswith("pbf: error: ")
    if args[0] != "nosuchcommand":
        assert cli(args[0], "--help").exit_code == 0
    assert "Usage:" in cli("--help").output


def test_a_byte_order_mark_is_accepted_and_a_trajectory_needs_an_hdf5_suffix(cli, tmp_path,
                                                                              monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = tmp_path / "bom.toml"
    scene.write_bytes(b"\xef\xbb\xbf" + small_scene_text(steps=2).encode())
    assert cli("validate", scene).exit_code == 0
    yml = tmp_path / "bom.yaml"
    yml.write_bytes(b"\xef\xbb\xbfdomain: {max: [0.6, 0.6, 0.3]}\n"
                    b"fluid: {spacing: 0.05, block: [{min: [0, 0, 0], max: [0.3, 0.3, 0.3]}]}\n")
    assert cli("validate", yml, "--backend", "numpy").exit_code == 0
    for name in ("out.txt", "out.h5.part", "out"):
        assert_one_line_error(cli("run", scene, "-q", "-o", name), "-o", "suffix", ".h5",
                              code=2)
    for name in ("out.hdf5", "out.HDF", "out.vtkhdf"):
        assert cli("validate", scene, "-o", name).exit_code == 0


def test_counts_are_singular_or_plural_and_values_are_shown_as_a_scene_writes_them(cli,
                                                                                  tmp_path):
    one = tmp_path / "one.toml"
    one.write_text(small_scene_text(steps=2, changes={"fluid.block.0.max": [0.05, 0.05, 0.05]}))
    result = cli("validate", one, "-o", tmp_path / "one.h5")
    assert result.exit_code == 0, result.output
    assert "valid (1 particle)" in result.stdout
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=2))
    err = assert_one_line_error(
        cli("validate", scene, "--set", "simulation.solver.warm_start=true",
            "--set", "simulation.iterations=1"), "simulation.solver.warm_start = true", code=2)
    assert "True" not in err
    err = assert_one_line_error(cli("validate", scene, "--set", "fluid.block.1.max=[1,1,1]"),
                                "fluid.block[1].min: missing; required", code=2)
    assert "None" not in err
    err = assert_one_line_error(
        cli("validate", scene, "--set", "obstacle.0.type=box", "--set", "obstacle.0.min=[0,0,0]",
            "--set", "obstacle.0.max=[0.6,0.6,0.3]"), "obstacle[0] = a table of type, min, max",
        code=2)
    assert "{" not in err and "'box'" not in err


def test_examples_lists_the_particles_that_validate_counts(cli, tmp_path, monkeypatch):
    from pbfcli.lattice import estimate_particle_count
    from pbfcli.scene import load_scene

    monkeypatch.chdir(tmp_path)
    listed = {line.split()[0]: line.split()[1] for line in cli("examples").stdout.splitlines()
              if line.startswith("  ") and "particles" in line}
    for name in ("drop_into_pool", "stirred_tank", "wave_tank"):  # obstacles take some
        checked = cli("validate", name)
        assert checked.exit_code == 0, checked.output
        assert f"valid ({listed[name]} particles)" in checked.stdout, (listed[name], checked)
        assert int(listed[name].replace(",", "")) < estimate_particle_count(load_scene(name))

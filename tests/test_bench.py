"""`pbf bench`: counts with k, M, B and G suffixes; --repeat N gives each figure's median with
its min and max, in the table and the JSON."""

from __future__ import annotations

import json

import pytest

from pbfcli.bench import parse_counts
from pbfcli.errors import InputError


@pytest.mark.parametrize("text, counts", [
    ("1B", [1_000_000_000]), ("2G", [2_000_000_000]), ("1.5b", [1_500_000_000]),
    ("2k,12k,1M", [2_000, 12_000, 1_000_000]), ("80K,1m", [80_000, 1_000_000]),
    ("500", [500]), ("1_000_000", [1_000_000]), ("10_000k", [10_000_000]),
])
def test_counts_take_k_m_b_and_g_suffixes(text, counts):
    assert parse_counts(text) == counts


@pytest.mark.parametrize("text", ["1T", "1kk", "k", "1_", "_1", "1__000.5_", "-1k", "0", "1e6"])
def test_a_count_that_is_none_is_refused_with_the_suffixes_named(text):
    with pytest.raises(InputError) as info:
        parse_counts(text)
    assert "at least 1" in str(info.value) or "suffixes k, M, B or G" in str(info.value)


def test_bench_accepts_1b_on_the_command_line_up_to_the_memory_check(cli):
    result = cli("bench", "--counts", "1B", "--steps", "1", "--backend", "numpy")
    assert "is not a count" not in result.stderr
    if result.exit_code:  # a machine without the memory says so, naming the count it scaled to
        assert result.exit_code == 2 and "particles need about" in result.stderr


def test_repeat_reports_the_median_min_and_max_in_the_table_and_the_json(cli, tmp_path):
    result = cli("bench", "--counts", "300", "--steps", "2", "--backend", "numpy", "--repeat",
                 "3", "--end-to-end", "--json", tmp_path / "rows.json")
    assert result.exit_code == 0, result.output
    header, line = result.output.splitlines()[:2]
    assert header.split()[:5] == ["particles", "ms/step", "min-max", "run", "ms/step"]
    (row,) = json.loads((tmp_path / "rows.json").read_text())
    assert row["repeats"] == 3
    assert row["ms_per_step_min"] <= row["ms_per_step"] <= row["ms_per_step_max"]
    assert row["end_to_end_ms_min"] <= row["end_to_end_ms"] <= row["end_to_end_ms_max"]
    assert f"{row['ms_per_step_min']:.3f}-{row['ms_per_step_max']:.3f}" in line.split()
    assert f"{row['end_to_end_ms_min']:.3f}-{row['end_to_end_ms_max']:.3f}" in line.split()


def test_without_repeat_the_table_has_no_spread_and_the_json_min_max_equal_the_figure(cli,
                                                                                       tmp_path):
    result = cli("bench", "--counts", "300", "--steps", "2", "--backend", "numpy", "--json",
                 tmp_path / "rows.json")
    assert result.exit_code == 0, result.output
    assert "min-max" not in result.output
    (row,) = json.loads((tmp_path / "rows.json").read_text())
    assert row["repeats"] == 1 and row["ms_per_step_min"] == row["ms_per_step"] == \
        row["ms_per_step_max"]


def test_the_scaled_bench_scene_is_built_from_typed_values():
    """The count's spacing and dt are typed values set on the scene: the scene they give is the
    one their --set strings give, and they are recorded in its overrides in that form."""
    from pbfcli.bench import scaled_scene, scaled_values
    from pbfcli.lattice import estimate_particle_count
    from pbfcli.scene import load_scene

    base = load_scene("bench").with_values({"simulation": {"precision": "float64",
                                                           "iterations": 3}})
    changes = scaled_values(base, 20_000)  # more than the scene's 6,656: a finer spacing
    spacing, dt = changes["fluid"]["spacing"], changes["simulation"]["dt"]
    assert isinstance(spacing, float) and spacing < base.get("fluid.spacing")
    assert dt == base.get("simulation.dt") * spacing / base.get("fluid.spacing")
    scene = scaled_scene(base, 20_000)
    assert abs(estimate_particle_count(scene) - 20_000) <= 0.05 * 20_000
    by_set = load_scene("bench", ["simulation.precision=float64", "simulation.iterations=3",
                                  f"fluid.spacing={spacing!r}", f"simulation.dt={dt!r}"])
    assert scene.resolved == by_set.resolved
    assert scene.overrides == ('simulation.precision="float64"', "simulation.iterations=3",
                               f"fluid.spacing={spacing!r}", f"simulation.dt={dt!r}")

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

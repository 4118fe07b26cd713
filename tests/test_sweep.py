"""pbf sweep on a real Dask cluster of two worker processes."""

import json
import re

import pytest

from pbfcli.sweep import pareto_front, worker_specs
from tests.conftest import CONFIGS

SWEEP = f"""
scene = "{CONFIGS / 'dam_break.toml'}"
set = ["fluid.spacing=0.075", "simulation.duration=0.1", "simulation.backend=cpu"]
[grid]
"simulation.iterations" = [1, 4]
"simulation.substeps" = [1, 2]
[reference]
set = ["simulation.iterations=12", "simulation.substeps=2", "simulation.precision=float64"]
"""


def test_sweep_writes_results_and_skips_done_variants(cli, tmp_path):
    pytest.importorskip("distributed")  # a real Dask cluster
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(SWEEP)
    out = tmp_path / "results"
    first = cli("sweep", sweep, "--workers", "2", "-o", out, "-q")
    assert first.exit_code == 0, first.output
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert (out / "results.csv").read_text().count("\n") == 5
    assert (out / "pareto.png").stat().st_size > 1000
    for row in rows:
        assert row["ms_per_step"] > 0 and row["position_error"] >= 0
    by_iter = {r["variant"]: r for r in rows}
    assert by_iter["simulation.iterations=4,simulation.substeps=2"]["mean_iterations"] == 4
    assert pareto_front(rows)
    second = cli("sweep", sweep, "--workers", "2", "-o", out, "-q")
    assert second.exit_code == 0
    assert "4 skipped" in second.output
    assert json.loads((out / "results.json").read_text()) == rows


def test_failed_variant_is_reported_and_the_sweep_goes_on(cli, tmp_path):
    pytest.importorskip("distributed")  # a real Dask cluster
    sweep = tmp_path / "bad.toml"
    sweep.write_text(SWEEP.replace('"simulation.substeps" = [1, 2]',
                                   '"simulation.substeps" = [1, -1]'))
    result = cli("sweep", sweep, "--workers", "2", "-o", tmp_path / "r", "-q")
    assert result.exit_code == 0
    rows = json.loads((tmp_path / "r" / "results.json").read_text())
    assert sum(r["status"] == "ok" for r in rows) == 2
    assert sum(r["status"] == "failed" for r in rows) == 2
    assert "simulation.substeps" in result.stderr


def test_one_worker_per_gpu_each_seeing_only_its_gpu():
    pytest.importorskip("distributed")
    specs = worker_specs([0, 1, 3], None)
    assert list(specs) == ["gpu0", "gpu1", "gpu3"]
    assert [s["options"]["env"]["CUDA_VISIBLE_DEVICES"] for s in specs.values()] == ["0", "1", "3"]
    assert all(s["options"]["nthreads"] == 1 for s in specs.values())
    assert len(worker_specs([], 3)) == 3


def test_gpu_scene_without_gpus_is_one_line_before_any_worker(cli, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    from pbfcli import backends

    monkeypatch.setattr(backends, "gpu_available", lambda: (False, "no CUDA device (test)"))
    monkeypatch.setattr("pbfcli.sweep.detect_gpus", lambda: [])
    sweep = tmp_path / "gpu.toml"
    sweep.write_text(SWEEP.replace('"simulation.backend=cpu"', '"simulation.backend=gpu"'))
    result = cli("sweep", sweep, "-o", tmp_path / "r", "-q")
    assert result.exit_code == 2
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and "backend = 'gpu'" in err and "no CUDA device" in err
    assert not (tmp_path / "r" / "results.json").exists()


def _spec(tmp_path, text=SWEEP):
    from pbfcli.sweep import load_sweep

    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return load_sweep(path, tmp_path / "out")


def test_variants_are_typed_changes_giving_the_scene_their_labels_set(tmp_path):
    """Past the sweep file, a variant is typed values on the base scene: the scene its label's
    KEY=VALUE strings give with --set, and the labels (the results' keys) as before."""
    from pbfcli.scene import load_scene

    grid = '"simulation.substeps" = [1, 2]\n'
    spec = _spec(tmp_path, SWEEP.replace(grid, grid + '"simulation.precision" = ["float32", '
                                         '"float64"]\n"physics.gravity" = [[0.0, -9.81, 0.0]]\n'))
    variants = spec.variants()
    assert len(variants) == 8
    label, changes = variants[-1]
    assert label == ('simulation.iterations=4,simulation.substeps=2,'
                     'simulation.precision="float64",physics.gravity=[0.0, -9.81, 0.0]')
    assert changes == {"simulation": {"iterations": 4, "substeps": 2, "precision": "float64"},
                       "physics": {"gravity": [0.0, -9.81, 0.0]}}
    base = spec.base_scene()
    for label, changes in variants:
        sets = tuple(re.split(r",(?=[a-z_.]+=)", label))  # the label's KEY=VALUE strings
        by_set = load_scene(spec.scene, spec.base + sets)
        assert base.with_values(changes).resolved == by_set.resolved


def test_a_variant_the_scene_refuses_is_a_failed_row_naming_the_key(tmp_path):
    from pbfcli.sweep import run_variant

    spec = _spec(tmp_path, SWEEP.replace('"simulation.substeps" = [1, 2]',
                                         '"simulation.substeps" = [-1]'))
    (label, changes), = [v for v in spec.variants() if v[0].startswith("simulation.iterations=1")]
    row = run_variant(spec.base_scene(), label, changes, reference={})
    assert row["status"] == "failed" and row["variant"] == label
    assert row["error"].startswith("SceneError") and "simulation.substeps = -1" in row["error"]


def test_the_reference_cache_key_is_the_sweep_files_set_lists(tmp_path):
    """A reference cached under the key of the sweep file's own set lists is reused."""
    import numpy as np

    from pbfcli.sweep import _reference

    spec = _spec(tmp_path)
    spec.folder.mkdir()
    key = json.dumps({"scene": str(spec.scene), "set": list(spec.base + spec.reference)})
    np.savez(spec.folder / "reference.npz", key=key, times=np.zeros(2),
             positions=np.zeros((2, 1, 3)), metrics=json.dumps([{}, {}]))

    class NoClient:
        def submit(self, *args, **kwargs):
            raise AssertionError("the cached reference was run again")

    ref = _reference(NoClient(), spec)
    assert list(ref["times"]) == [0.0, 0.0] and ref["metrics"] == [{}, {}]

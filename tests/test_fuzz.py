"""Input hardening, property-based: any scene document gives a scene or an InputError; any file
given to `pbf info` / the Trajectory reader gives a description or an InputError; never a
traceback. And no path inside a scene makes pbf write outside where the user said."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbfcli import Trajectory, loads_scene, run_scene
from pbfcli.errors import InputError
from pbfcli.info import format_info, trajectory_info
from tests.conftest import small_scene_text

FAST = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
BASE_TOML = small_scene_text(steps=4)
BASE_DOC = loads_scene(BASE_TOML).resolved


def scene_or_input_error(text: str, fmt: str):
    try:
        scene = loads_scene(text, fmt)
    except InputError as exc:  # (a key holding a newline still gives a 2-line message)
        assert str(exc), exc
        return None
    from pbfcli.backends import resolve_backend_name
    from pbfcli.lattice import initial_particles
    from pbfcli.params import SimParams
    try:  # what `pbf validate` does after loading
        params = SimParams.from_scene(scene)
        initial_particles(scene, params, resolve_backend_name("cpu")[0])
    except InputError:
        return None
    return scene


# ----------------------------------------------------------------- scene documents
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)
keys = st.sampled_from(["simulation.dt", "simulation.steps", "simulation.iterations",
                        "simulation.precision", "fluid.spacing", "fluid.block", "domain.max",
                        "domain.min", "output.fps", "output.fields", "physics.vorticity",
                        "obstacle", "render.size", "simulation.backend", "nonsense.key",
                        "fluid", "output.path"])


def _set(doc: dict, key: str, value):
    node = doc
    parts = key.split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value


@FAST
@given(st.lists(st.tuples(keys, values), min_size=1, max_size=4),
       st.sampled_from(["yaml", "json-as-yaml"]))
def test_generated_scene_documents(edits, fmt):
    doc = json.loads(json.dumps(BASE_DOC))
    for key, value in edits:
        _set(doc, key, value)
    try:
        text = yaml.safe_dump(doc) if fmt == "yaml" else json.dumps(doc)
    except (ValueError, TypeError):
        return
    scene_or_input_error(text, "yaml")


@FAST
@given(st.data())
def test_mutated_scene_text(data):
    fmt = data.draw(st.sampled_from(["toml", "yaml"]))
    text = BASE_TOML if fmt == "toml" else yaml.safe_dump(BASE_DOC)
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["delete", "insert", "replace", "dup_line", "cut"]))
        i = data.draw(st.integers(0, max(0, len(text) - 1)))
        if op == "delete":
            text = text[:i] + text[i + data.draw(st.integers(1, 20)):]
        elif op == "insert":
            text = text[:i] + data.draw(st.text(max_size=10)) + text[i:]
        elif op == "replace":
            text = text[:i] + data.draw(st.sampled_from(
                list("[]{}=:-#\"'\n\t0.,") + ["1e400", "nan", "-1", "&a", "*a", "!!python/name:os.system"])) + text[i + 1:]
        elif op == "dup_line":
            lines = text.splitlines(True)
            k = data.draw(st.integers(0, max(0, len(lines) - 1)))
            text = "".join(lines[:k + 1] + lines[k:])
        else:
            text = text[:i]
    scene_or_input_error(text, fmt)


def test_a_mutated_scene_that_loads_also_runs(tmp_path):
    scene = loads_scene(BASE_TOML.replace("iterations = 4", "iterations = 0"))
    summary = run_scene(scene, tmp_path / "ok.h5")
    assert summary.frames == 3


# ----------------------------------------------------------------- trajectory files
@pytest.fixture(scope="module")
def good(tmp_path_factory):
    out = tmp_path_factory.mktemp("good") / "good.h5"
    run_scene(loads_scene(small_scene_text(steps=8)), out)
    return out


def info_or_input_error(path):
    try:
        info = trajectory_info(path)
        format_info(info)
        json.dumps(info)
        with Trajectory(path) as traj:
            for k in range(traj.n_frames):
                traj.positions(k)
                for name in traj.fields:
                    traj.field(name, k)
            traj.metrics()
            if traj.n_frames:
                traj.resume_state()
    except InputError as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)


@FAST
@given(st.floats(0, 1))
def test_truncated_trajectories(good, tmp_path, fraction):
    data = good.read_bytes()
    bad = tmp_path / "cut.h5"
    bad.write_bytes(data[:int(len(data) * fraction)])
    info_or_input_error(bad)


@FAST
@given(st.lists(st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=16)),
                min_size=1, max_size=6))
def test_corrupted_trajectories(good, tmp_path, flips):
    info_or_input_error(flipped_copy(good, tmp_path, flips))


def flipped_copy(source, tmp_path, flips):
    """A copy of ``source`` with each (where, junk) of ``flips`` written over its bytes at the
    fraction ``where`` of the file."""
    data = bytearray(source.read_bytes())
    for where, junk in flips:
        i = int(where * (len(data) - len(junk)))
        data[i:i + len(junk)] = junk
    bad = tmp_path / "flipped.h5"
    bad.write_bytes(bytes(data))
    return bad


@FAST
@given(st.binary(max_size=4096))
def test_random_bytes(tmp_path, blob):
    bad = tmp_path / "random.h5"
    bad.write_bytes(blob)
    info_or_input_error(bad)


def _all_objects(path):
    names = []
    with h5py.File(path, "r") as f:
        f.visit(names.append)
        attrs = [(name, a) for name in ["pbf", "VTKHDF", "VTKHDF/Steps"]
                 for a in f[name].attrs]
    return names, attrs


@pytest.fixture(scope="module")
def objects(good):
    return _all_objects(good)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_missing_or_replaced_datasets(good, tmp_path, objects, data):
    names, attrs = objects
    bad = tmp_path / "missing.h5"
    shutil.copy(good, bad)
    with h5py.File(bad, "r+") as f:
        if data.draw(st.booleans()):
            name = data.draw(st.sampled_from(names))
            if name in f:
                del f[name]
            if data.draw(st.booleans()):  # put something of the wrong kind there
                f[name] = data.draw(st.sampled_from([np.arange(3), np.float64(1.5),
                                                     np.array([b"x"])]))
        else:
            group, attr = data.draw(st.sampled_from(attrs))
            del f[group].attrs[attr]
            if data.draw(st.booleans()):
                f[group].attrs[attr] = data.draw(st.sampled_from(["junk", -5, [1, 2], 1e300]))
    info_or_input_error(bad)


def test_hdf5_files_of_another_program(cli, tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:  # an older superblock, no pbf layout
        f["data"] = np.arange(10)
        f.create_group("pbf")
    for path in (other, tmp_path / "missing.h5", tmp_path):
        with pytest.raises(InputError):
            trajectory_info(path)
        result = cli("info", path)
        assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
        assert "Traceback" not in result.output


def test_info_json(cli, good):
    result = cli("info", good, "--json")
    assert result.exit_code == 0
    info = json.loads(result.output)
    assert info["state"] == "complete" and info["frames"] == info["frames_expected"] == 5
    assert info["backend"] == "cpu" and not info["resumable"]
    assert set(info["metrics"]["avg_density_error"]) == {"first", "last", "min", "max"}


# ----------------------------------------------------------------- where pbf writes
@pytest.mark.parametrize("path", ["../escape.h5", "/tmp/pbf-absolute-escape.h5",
                                  "sub/../../escape.h5"])
def test_a_scene_cannot_send_the_output_elsewhere(cli, tmp_path, monkeypatch, path):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    scene = work / "s.toml"
    scene.write_text(small_scene_text(steps=4) + f'path = "{path}"\n')
    result = cli("run", scene, "-q")
    assert result.exit_code == 2, result.output
    assert "output.path" in result.stderr and "-o" in result.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["s.toml", "work"]


def test_the_user_may_send_the_output_anywhere(cli, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    scene = work / "s.toml"
    scene.write_text(small_scene_text(steps=4) + 'path = "inside.h5"\n')
    assert cli("run", scene, "-q").exit_code == 0 and (work / "inside.h5").exists()
    assert cli("run", scene, "-q", "--set", "output.path=../set.h5").exit_code == 0
    assert cli("run", scene, "-q", "-o", tmp_path / "o.h5").exit_code == 0
    assert (tmp_path / "set.h5").exists() and (tmp_path / "o.h5").exists()

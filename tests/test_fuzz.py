"""Input hardening, property-based: any scene document gives a scene or an InputError; any file
given to `pbf info` / the Trajectory reader gives a description or an InputError; never a
traceback. And no path inside a scene makes pbf write outside where the user said."""

from __future__ import annotations

import json
import shutil
import tomllib

import h5py
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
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
#: the base scene as each format's own parser reads its text (test_mutated_scene_text)
BASE_PARSED = {"toml": tomllib.loads(BASE_TOML), "yaml": yaml.safe_load(yaml.safe_dump(BASE_DOC))}


def refusal_is_one_line(exc: InputError) -> None:
    """A refusal says what is wrong on one line."""
    lines = str(exc).splitlines()
    assert len(lines) == 1 and lines[0].strip(), str(exc)


def scene_or_input_error(text: str, fmt: str):
    """The scene ``text`` gives, or None where it is refused with an InputError of one line;
    any other exception propagates (and fails the test)."""
    try:
        scene = loads_scene(text, fmt)
    except InputError as exc:
        refusal_is_one_line(exc)
        return None
    from pbfcli.backends import resolve_backend_name
    from pbfcli.lattice import initial_particles
    from pbfcli.params import SimParams
    try:  # what `pbf validate` does after loading
        params = SimParams.from_scene(scene)
        initial_particles(scene, params, resolve_backend_name("cpu")[0])
    except InputError as exc:
        refusal_is_one_line(exc)
        return None
    return scene


def _repeats_a_key(text: str) -> bool:
    """Whether a YAML text holds a mapping with a key twice."""
    nodes = [yaml.compose(text, Loader=yaml.SafeLoader)]
    while nodes:
        node = nodes.pop()
        if isinstance(node, yaml.MappingNode):
            keys = [key.value for key, _ in node.value]
            if len(set(keys)) < len(keys):
                return True
            nodes.extend(value for _, value in node.value)
        elif isinstance(node, yaml.SequenceNode):
            nodes.extend(node.value)
    return False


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


#: values each key allows (in the base scene, whatever the other edits of this list)
valid_values = {
    "simulation.iterations": st.integers(0, 20),
    "simulation.steps": st.integers(1, 40),
    "simulation.precision": st.sampled_from(["float32", "float64"]),
    "simulation.backend": st.sampled_from(["auto", "cpu", "numpy"]),
    "fluid.spacing": st.sampled_from([0.05, 0.06, 0.075, 0.1]),
    "output.fps": st.sampled_from([25, 50, 125, 250]),
    "physics.vorticity": st.fixed_dictionaries({"epsilon": st.floats(0.0, 0.01)}),
    "domain.max": st.lists(st.floats(0.3, 1.0), min_size=3, max_size=3),
}
valid_edits = st.sampled_from(sorted(valid_values)).flatmap(
    lambda key: st.tuples(st.just(key), valid_values[key], st.just(True)))
any_edits = st.tuples(keys, values, st.just(False))


def _get(doc: dict, key: str):
    node = doc
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def surely_invalid(doc: dict) -> bool:
    """Whether a document breaks a rule whatever else it holds: an unknown section, a negative
    iteration count, a spacing that is not positive."""
    iterations, spacing = _get(doc, "simulation.iterations"), _get(doc, "fluid.spacing")
    return ("nonsense" in doc
            or (type(iterations) is int and iterations < 0)
            or (type(spacing) in (int, float) and not spacing > 0))


@FAST
@given(st.lists(st.one_of(valid_edits, any_edits), min_size=1, max_size=4),
       st.sampled_from(["yaml", "json-as-yaml"]))
def test_generated_scene_documents(edits, fmt):
    """Allowed values load and are what the scene holds; a document that surely breaks a
    rule is refused; anything else loads or is refused in one line."""
    doc = json.loads(json.dumps(BASE_DOC))
    for key, value, _ in edits:
        _set(doc, key, value)
    try:
        text = yaml.safe_dump(doc) if fmt == "yaml" else json.dumps(doc)
    except (ValueError, TypeError):
        return
    scene = scene_or_input_error(text, "yaml")
    if all(valid for _, _, valid in edits):
        assert scene is not None, edits
        for key, value, _ in edits:
            assert scene.get(key) == _get(doc, key), key
    if surely_invalid(doc):
        assert scene is None, edits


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
    scene = scene_or_input_error(text, fmt)
    # what the format's own parser makes of the text decides the cases it can decide
    try:
        doc = tomllib.loads(text) if fmt == "toml" else yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError):
        assert scene is None, text  # malformed: refused
        return
    except ValueError:  # e.g. an integer of more digits than Python converts
        assert scene is None, text
        return
    if doc == BASE_PARSED[fmt] and not (fmt == "yaml" and _repeats_a_key(text)):
        # the same document (the edits undone, or only layout); YAML's parser keeps the last of
        # repeated keys where the scene loader refuses them
        assert scene is not None and scene.resolved == BASE_DOC, text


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


def info_or_input_error(path) -> bool:
    """Whether every part of the trajectory at ``path`` reads back (True) or it is refused with
    an InputError of one line (False); any other exception propagates."""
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
        return False
    return True


@FAST
@given(st.floats(0, 1))
@example(1.0)
def test_truncated_trajectories(good, tmp_path, fraction):
    data = good.read_bytes()
    bad = tmp_path / "cut.h5"
    bad.write_bytes(data[:int(len(data) * fraction)])
    assert info_or_input_error(bad) or fraction < 1  # the whole file reads


@FAST
@given(st.lists(st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=16)),
                min_size=1, max_size=6))
def test_corrupted_trajectories(good, tmp_path, flips):
    bad = flipped_copy(good, tmp_path, flips)
    # bytes written over with what they held: the file reads
    assert info_or_input_error(bad) or bad.read_bytes() != good.read_bytes()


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
    assert not info_or_input_error(bad)  # no trajectory: refused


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

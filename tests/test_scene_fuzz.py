"""Ten thousand hostile scenes, each refused in one line or accepted: never a traceback.

Every shipped scene is mutated at random (seeded): keys added, replaced or deleted, values from
the classes that broke pbf before (numbers beyond a float, subnormals, integers of thousands of
digits, deep nesting, dotted and control-character keys, YAML aliases), and its text cut or
flipped. Each goes through what `pbf validate` does.
"""

from __future__ import annotations

import json
import random

import yaml

from pbfcli.errors import InputError
from pbfcli.lattice import estimate_particle_count, initial_particles
from pbfcli.params import SimParams
from pbfcli.scene import PARAMETERS, loads_scene, read_document
from tests.conftest import CONFIGS

CASES = 10_000
HOSTILE = [0, -1, 1, 10**400, -(10**30), 5e-324, 1e-40, 1e40, 1e308, -1e308, 3.5e38, -0.0,
           0.5, 2.0, 1e-6, "auto", "", "x" * 300, "\x1b[31m", True, None, [], {}, [1, 2],
           [0.0, 0.0, 0.0], [1e300, 0.0, 0.0], [5e-324] * 3, [[[[[[1]]]]]], {"a": {"b": 1}},
           "float64", "gpu", 2**63, 4.0, 1000, 7]
KEYS = sorted({k.replace("[]", "") for k in PARAMETERS}) + [
    "fluid.spacing", "nonsense", "fluid.block", "obstacle", "physics.tensile",
    "physics.vorticity", "simulation", "a.b.c.d.e.f", "\x00", "k\ny"]


def _nest(depth: int):
    value: object = 1
    for _ in range(depth):
        value = [value]
    return value


def _mutate(doc: dict, rng: random.Random) -> dict:
    for _ in range(rng.randint(1, 3)):
        key = rng.choice(KEYS)
        parts = key.split(".")
        if rng.random() < 0.1:  # a quoted dotted key at some level
            parts = [key]
        node = doc
        for part in parts[:-1]:
            nxt = node.get(part) if isinstance(node, dict) else None
            if isinstance(nxt, list) and nxt and isinstance(nxt[0], dict):
                nxt = nxt[0]
            if not isinstance(nxt, dict):
                nxt = {}
                node[part] = nxt
            node = nxt
        roll = rng.random()
        if roll < 0.15:
            node.pop(parts[-1], None)
        elif roll < 0.2:
            node[parts[-1]] = _nest(rng.choice([50, 3000]))
        else:
            node[parts[-1]] = rng.choice(HOSTILE)
    return doc


def _texts(rng: random.Random, bases: list[tuple[dict, str]]):
    doc, toml_text = rng.choice(bases)
    kind = rng.random()
    if kind < 0.6:
        mutated = _mutate(json.loads(json.dumps(doc)), rng)
        try:
            if rng.random() < 0.5:
                return yaml.safe_dump(mutated), "yaml"
            return json.dumps(mutated), "yaml"
        except (ValueError, TypeError, RecursionError):
            return json.dumps(doc), "yaml"
    if kind < 0.8:  # text damage: a cut, a flipped character, a repeated line
        chars = list(toml_text)
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(chars))
            chars[i] = rng.choice(['"', "[", "]", "=", "\n", "\x00", "9", "e", ".", "&", "*"])
        text = "".join(chars)
        return (text[: rng.randrange(len(text))] if rng.random() < 0.3 else text), "toml"
    aliases = rng.randint(2, 9)  # YAML aliases repeated inside aliases
    lines = ['a0: &a0 [1, 2, 3, 4, 5, 6, 7, 8, 9]']
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, aliases)]
    lines += ["domain: {max: [1, 1, 1]}", f"fluid: {{block: [{{min: [0, 0, 0], max: *a{aliases - 1}}}]}}"]
    return "\n".join(lines), "yaml"


def _validate(text: str, fmt: str) -> None:
    """What `pbf validate` does; the lattice only where it is small enough to build here."""
    scene = loads_scene(text, fmt)
    params = SimParams.from_scene(scene)
    if estimate_particle_count(scene) <= 20_000:
        initial_particles(scene, params, "cpu")


def test_ten_thousand_hostile_scenes_never_reach_an_internal_error():
    rng = random.Random(20261216)
    bases = []
    for path in sorted(CONFIGS.iterdir()):
        if path.suffix in (".toml", ".yaml"):
            doc, text, _ = read_document(path)
            bases.append((doc, text if path.suffix == ".toml" else ""))
    bases = [(d, t) for d, t in bases if t] + [(d, json.dumps(d)) for d, t in bases if not t]
    internal, refused = [], 0
    for case in range(CASES):
        text, fmt = _texts(rng, bases)
        try:
            _validate(text, fmt)
        except InputError as exc:
            refused += 1
            message = str(exc)
            assert message and "\n" not in message.strip() or fmt == "toml", (case, message)
        except Exception as exc:  # an internal error: the traceback a user would have seen
            internal.append((case, f"{type(exc).__name__}: {exc}"[:200], text[:200]))
    print(f"{CASES} scenes: {refused} refused in one line, {CASES - refused} accepted, "
          f"{len(internal)} internal errors")
    assert not internal, internal[:5]
    assert refused > CASES // 4  # the mutations do reach the checks


def _hostile_toml(parts: int) -> dict[str, str]:
    """Scene texts whose keys cost Python's TOML parser time and memory quadratic in size."""
    return {
        "dotted-key": "a" + ".a" * parts + " = 1\n",
        "dotted-header": "[" + "a." * parts + "a]\n",
        "array-header": "[[" + "a." * parts + "a]]\n",
        "inline-dotted-key": "x = {" + "a." * parts + "a = 1}\n",
        "quoted-parts": "x" + '."=.="' * parts + " = 1\n",
        "after-a-string": 'x = "a.b"\n' + "'k'." * parts + "k = 1\n",
        "after-an-array": "x = [\n  1.5,\n]\n" + "a." * parts + "a = 1\n",
        "many-headers": "".join(f"[t{i}.a.b.c.d]\n" for i in range(parts)),
        "deep-inline-tables": "x = " + "{a = " * parts + "1" + "}" * parts + "\n",
    }


def test_hostile_toml_keys_are_refused_before_the_parser_runs(monkeypatch):
    import pbfcli.scene

    class NoParser:
        @staticmethod
        def loads(text):
            raise AssertionError("the TOML parser ran on a hostile text")

    monkeypatch.setattr(pbfcli.scene, "tomllib", NoParser)
    for parts in (20_000, 100_000):
        for shape, text in _hostile_toml(parts).items():
            try:
                loads_scene(text)
            except InputError as exc:
                assert "\n" not in str(exc) and ("key" in str(exc) or "larger" in str(exc)), shape
            else:
                raise AssertionError(f"{shape} of {parts} parts was accepted")
    from pbfcli.scene import apply_overrides
    try:
        apply_overrides({}, ["x={" + "a." * 50_000 + "a = 1}"])
    except InputError as exc:
        assert "--set" in str(exc)
    else:
        raise AssertionError("a --set value of a hostile inline table was accepted")


def test_what_the_key_guard_lets_through_is_what_a_scene_holds():
    """Dots in strings, numbers, comments and multi-line arrays are no key's parts."""
    text = (CONFIGS / "dam_break.toml").read_text() + (
        '\n# a.b.c.d.e.f.g.h.i.j.k\n[sim2]\ncolor_by = "speed" # x.y.z.w.v.u.t.s.r\n'
        "[[obstacle]]\ntype = 'mesh'\npath = 'a.b.c.d.e.f.g.h.i.j.obj'\n"
        '[obstacle.motion]\ntype = "keyframes"\naxis = [0.0, 1.0, 0.0]\n'
        "center = [0.5, 0.1, 0.15]\ntimes = [\n  0.0, 0.5,\n  1.0, 1.5, 2.5,\n]\n"
        'angles = [0.0, 1.5, 2.5, 3.5, 4.5]\nnote = """a.b.c.d.e.f.g.h.i.j.k = 1\n"""\n')
    from pbfcli.scene_guard import check_toml_keys
    check_toml_keys(text)  # nothing refused
    import tomllib
    assert tomllib.loads(text)["obstacle"][0]["motion"]["times"][-1] == 2.5


def test_hostile_yaml_is_refused_in_one_line():
    shapes = {
        "deep-flow": "x: " + "[" * 100_000 + "1" + "]" * 100_000,
        "deep-flow-mapping": "x: " + "{a: " * 50_000 + "1" + "}" * 50_000,
        "wide-aliases": "a: &a [" + ",".join(["1"] * 1000) + "]\nb: [" +
                        ",".join(["*a"] * 50_000) + "]\n",
        "too-large": "a: 1\n" * 300_000,
    }
    for shape, text in shapes.items():
        try:
            loads_scene(text, "yaml")
        except InputError as exc:
            assert "\n" not in str(exc), shape
        else:
            raise AssertionError(f"{shape} was accepted")

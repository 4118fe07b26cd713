"""The tests' scenes as TOML text: one ordinary tiny scene and the keys a test changes in it.

``scene_text({"simulation.steps": 4, "physics.vorticity.epsilon": 0.1})`` is the tiny scene
(216 particles in a 0.6 x 0.6 x 0.3 m tank, on the CPU) with those keys set; a value of None
takes a key out. The other bases (``base=``) are scenes several tests share: a dam break, a
tank with room for obstacles below its fluid, and a scene with every physics term on. Texts
that are the input under test (malformed TOML, fuzz inputs, byte-order marks) stay literal in
their tests.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

#: 216 particles (a 0.3 m cube at spacing 0.05) in a 0.6 x 0.6 x 0.3 m tank, 10 steps
SMALL_SCENE = {
    "simulation": {"steps": 10, "dt": 0.004, "iterations": 4, "precision": "float64",
                   "backend": "cpu"},
    "fluid": {"spacing": 0.05,
              "block": [{"min": [0.0, 0.0, 0.0], "max": [0.3, 0.3, 0.3]}]},
    "domain": {"max": [0.6, 0.6, 0.3]},
    "output": {"fps": 125},
}

#: 800 particles: a 0.25 x 0.5 x 0.1 m column in a 1.0 x 0.75 x 0.1 m tank, 30 steps
DAM_BREAK_SCENE = {
    "simulation": {"steps": 30, "dt": 0.004, "iterations": 4, "precision": "float64",
                   "backend": "cpu"},
    "fluid": {"spacing": 0.025,
              "block": [{"min": [0.0, 0.0, 0.0], "max": [0.25, 0.5, 0.1]}]},
    "domain": {"max": [1.0, 0.75, 0.1]},
    "output": {"fps": 25},
}

#: 240 particles: a 0.4 x 0.16 x 0.24 m slab (spacing 0.04) over 0.16 m of room for obstacles
OBSTACLE_TANK = {
    "simulation": {"steps": 20, "dt": 0.004, "precision": "float64", "backend": "cpu"},
    "fluid": {"spacing": 0.04,
              "block": [{"min": [0.0, 0.16, 0.0], "max": [0.4, 0.32, 0.24]}]},
    "domain": {"max": [0.4, 0.44, 0.24]},
    "output": {"fps": 125},
}

#: every physics term on (tensile E5, vorticity E7, XSPH E8, restitution and friction) and one
#: obstacle of each analytic type: 512 particles, 10 steps, the default backend; no
#: physics.relaxation (its tests set it)
ALL_TERMS_SCENE = {
    "simulation": {"steps": 10, "dt": 0.004, "iterations": 3, "precision": "float64"},
    "fluid": {"spacing": 0.05,
              "block": [{"min": [0.2, 0.2, 0.2], "max": [0.6, 0.6, 0.6]}]},
    "physics": {"gravity": [0.0, -9.81, 0.0],
                "tensile": {"k": 0.1, "n": 4, "dq": 0.2},
                "vorticity": {"epsilon": 0.01},
                "viscosity": {"xsph": 0.05}},
    "domain": {"min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 1.0], "restitution": 0.3,
               "friction": 0.2},
    "obstacle": [
        {"type": "sphere", "center": [0.5, 0.1, 0.5], "radius": 0.12},
        {"type": "box", "min": [0.05, 0.0, 0.05], "max": [0.2, 0.15, 0.2]},
        {"type": "plane", "point": [0.0, 0.03, 0.0], "normal": [0.0, 1.0, 0.1]},
    ],
}


def scene_document(changes: dict | None = None, base: dict = SMALL_SCENE) -> dict:
    """``base`` (a scene document) with each dotted key of ``changes`` set, or taken out where
    its value is None; a number in a key indexes an array of tables (``fluid.block.0.max``)."""
    doc = copy.deepcopy(base)
    for key, value in (changes or {}).items():
        *path, last = key.split(".")
        node = doc
        for part in path:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = value
        elif value is None:
            node.pop(last, None)
        else:
            node[last] = copy.deepcopy(value)
    return doc


def scene_text(changes: dict | None = None, base: dict = SMALL_SCENE) -> str:
    """The TOML text of :func:`scene_document`. ``[output]`` is written last, so that a test
    may append a key of it to the text."""
    return toml_text(scene_document(changes, base))


def write_scene(folder: Path, changes: dict | None = None, name: str = "scene.toml",
                base: dict = SMALL_SCENE) -> Path:
    """:func:`scene_text` written to ``folder / name``; returns the path."""
    path = Path(folder) / name
    path.write_text(scene_text(changes, base))
    return path


def toml_text(doc: dict) -> str:
    """A scene document (sections of keys, tables and arrays of tables) as TOML."""
    lines: list[str] = []
    order = sorted(doc, key=lambda section: section == "output")  # stable: output last
    for section in order:
        _table(lines, [section], doc[section])
    return "\n".join(lines).lstrip("\n") + "\n"


def _table(lines: list[str], path: list[str], table, array: bool = False) -> None:
    if isinstance(table, list):  # an array of tables
        for item in table:
            _table(lines, path, item, array=True)
        return
    name = ".".join(path)
    nested = [(key, value) for key, value in table.items()
              if isinstance(value, dict) or (isinstance(value, list) and value
                                             and all(isinstance(v, dict) for v in value))]
    keys = [(key, value) for key, value in table.items() if (key, value) not in nested]
    if keys or array or not nested:  # a table of tables only needs no header of its own
        lines += ["", f"[[{name}]]" if array else f"[{name}]"]
        lines += [f"{key} = {_value(value)}" for key, value in keys]
    for key, value in nested:
        _table(lines, [*path, key], value)


def _value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"no TOML for {value!r}")

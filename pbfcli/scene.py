"""Scenes: the parameter registry, TOML/YAML loading, ``--set`` overrides and validation.

One registry (:data:`PARAMETERS`, :data:`SECTIONS`) describes every key a scene may hold: its
type, unit, default, allowed range and meaning. Validation, error messages and the README's
parameter table are all generated from it (``python -m pbfcli.scene`` prints the table).

A section that is absent is off: ``[physics.vorticity]`` present enables vorticity confinement,
absent means the term is neither compiled nor launched.
"""

from __future__ import annotations

import copy
import difflib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from .errors import InputError, SceneError
from .examples import scene_file
from .inflow import check_inflow
from .mesh import load_mesh, resolve_mesh_path
from .scene_guard import check_size, check_toml_keys

REQUIRED = object()  # sentinel default: the key must be given
MAX_STEPS = 10**12  # most solver steps a run may ask for (a run of years on any machine)
# Image sides in pixels, for the scene's render.size and `pbf render` alike. VTK's EGL window on
# Mesa's llvmpipe renders up to 16384 a side (16385 comes back as garbage, with no error); 8192
# keeps a margin below that and bounds a frame to 192 MiB of RGB (seconds each on a CPU).
MIN_IMAGE_SIDE = 16
MAX_IMAGE_SIDE = 8192


@dataclass(frozen=True)
class Param:
    """One scene key: its type, unit, default, allowed range and meaning."""

    key: str  # dotted path; "[]" marks an array of tables, e.g. "fluid.block[].min"
    kind: str  # float | int | str | bool | vec3 | size2 | fields | float_or_auto | floats | vec3s
    default: Any
    unit: str
    description: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # True: value must be > low (not >=)
    high_open: bool = False
    choices: tuple[str, ...] = ()

    def allowed(self) -> str:
        """Human description of the values this key accepts."""
        if self.kind in ("str",) and self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "fields":
            return "a list drawn from " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "vec3":
            return "a list of 3 finite numbers"
        if self.kind == "floats":
            return "a list of finite numbers"
        if self.kind == "vec3s":
            return "a list of [x, y, z] lists of finite numbers"
        if self.kind == "vec2":
            return "a list of 2 finite numbers > 0"
        if self.kind == "size2":
            return (f"a list of 2 integers [width, height], each {MIN_IMAGE_SIDE} to "
                    f"{MAX_IMAGE_SIDE} (what the renderer draws)")
        if self.kind == "bool":
            return "true or false"
        noun = {"int": "an integer", "float": "a finite number",
                "float_or_auto": "a finite number or \"auto\""}.get(self.kind, self.kind)
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {_fmt(self.low)}")
        if self.high is not None:
            parts.append(f"{'<' if self.high_open else '<='} {_fmt(self.high)}")
        return noun + (" " + " and ".join(parts) if parts else "")


@dataclass(frozen=True)
class Section:
    key: str
    array: bool  # an array of tables ([[fluid.block]])
    description: str
    enables: str = ""  # the term this section switches on, if any


def _fmt(x: float) -> str:
    return f"{x:g}"


SECTIONS: dict[str, Section] = {s.key: s for s in [
    Section("simulation", False, "time stepping, solver and precision"),
    Section("simulation.solver", False, "faster-converging constraint iterations: "
            "over-relaxation (Macklin et al. 2014), Chebyshev semi-iteration (Wang 2015); "
            "absent = plain Jacobi", "solver"),
    Section("fluid", False, "the fluid material and its initial lattice"),
    Section("fluid.block[]", True, "boxes of fluid on a cubic lattice"),
    Section("fluid.sphere[]", True, "balls of fluid on a cubic lattice"),
    Section("physics", False, "gravity and constraint relaxation"),
    Section("physics.tensile", False, "artificial pressure s_corr (E5)", "tensile"),
    Section("physics.vorticity", False, "vorticity confinement (E7)", "vorticity"),
    Section("physics.viscosity", False, "XSPH viscosity (E8)", "viscosity"),
    Section("domain", False, "the tank: particles stay inside this box"),
    Section("obstacle[]", True, "obstacles (signed distance, same response as walls)",
            "obstacles"),
    # ---- kinematic motion and moving walls (pbfcli.motion)
    Section("obstacle[].motion", False, "the obstacle's prescribed motion (pbfcli.motion: its "
            "surface velocity enters the collision response)", "motion"),
    Section("domain.piston", False, "one face of the tank moves as a piston (a wave maker): a "
            "plane at that face, `position` from it, with the motion given", "motion"),
    Section("domain.piston.motion", False, "the piston's prescribed motion", "motion"),
    # ---- end of motion
    # inflow and outflow (pbfcli.inflow)
    Section("emitter[]", True, "inlets that add fluid: a disc or rectangle emitting layers of "
            "particles at the fluid spacing along its direction", "emitters"),
    Section("sink[]", True, "outlets: boxes that remove every particle entering them", "sinks"),
    Section("output", False, "the HDF5 trajectory"),
    Section("render", False, "defaults for `pbf render`"),
]}

MOTION_TYPES = ("oscillate", "rotate", "keyframes")
#: keys each motion type needs, and those it may take
MOTION_KEYS = {"oscillate": (("axis", "amplitude", "period"), ()),
               "rotate": (("axis", "center", "angular_velocity"), ()),
               "keyframes": (("times",), ("positions", "angles", "axis", "center",
                                          "interpolation"))}


def _motion_params(prefix: str) -> list[Param]:
    """The keys of one motion table (``obstacle[].motion``, ``domain.piston.motion``)."""
    return [
        Param(f"{prefix}.type", "str", REQUIRED, "", "oscillate: x = axis A sin(2 pi t / T); "
              "rotate: about axis through center; keyframes: interpolated keys",
              choices=MOTION_TYPES),
        Param(f"{prefix}.axis", "vec3", None, "", "oscillate: direction of travel; rotate and "
              "keyframes' angles: rotation axis (normalised)"),
        Param(f"{prefix}.amplitude", "float", None, "m", "oscillate: amplitude A (half the "
              "stroke)", 0.0, None),
        Param(f"{prefix}.period", "float", None, "s", "oscillate: period T", 0.0, None,
              low_open=True),
        Param(f"{prefix}.center", "vec3", None, "m", "rotate and keyframes: a point on the "
              "rotation axis"),
        Param(f"{prefix}.angular_velocity", "float", None, "rad/s", "rotate: angular "
              "velocity (right-handed about axis)"),
        Param(f"{prefix}.times", "floats", None, "s", "keyframes: key times, increasing"),
        Param(f"{prefix}.positions", "vec3s", None, "m", "keyframes: displacement at each key "
              "time"),
        Param(f"{prefix}.angles", "floats", None, "deg", "keyframes: rotation about axis "
              "through center at each key time"),
        Param(f"{prefix}.interpolation", "str", None, "", "keyframes: between keys, linear or "
              "smooth (smoothstep: velocity zero at the keys; absent = linear)",
              choices=("linear", "smooth")),
    ]


PARAMETERS: dict[str, Param] = {p.key: p for p in [
    # simulation
    Param("simulation.duration", "float", 2.0, "s", "simulated time (ignored when steps is given)",
          0.0, None, low_open=True),
    Param("simulation.steps", "int", None, "", "number of dt steps to run instead of duration",
          1, MAX_STEPS),
    Param("simulation.dt", "float_or_auto", 0.004, "s", "time per step (each split into "
          "substeps); \"auto\": CFL-limited, dt = cfl h / v_max, chosen per frame", 0.0, 1.0,
          low_open=True),
    Param("simulation.cfl", "float", 0.4, "", "Courant number of dt = \"auto\"", 0.0, 1.0,
          low_open=True),
    Param("simulation.substeps", "int", 1, "", "solver steps per dt, each of dt/substeps", 1, 1000),
    Param("simulation.iterations", "int", 4, "", "constraint iterations per solver step", 0, 1000),
    Param("simulation.max_density_error", "float", None, "%", "adaptive solve: iterate until "
          "the average density error is below this (iterations is then ignored)", 0.0, 100.0,
          low_open=True),
    Param("simulation.density_error_warning", "float", 1.0, "%", "after the run, warn when "
          "the average density error over the run exceeds this", 0.0, 100.0),
    Param("simulation.max_iterations", "int", 100, "", "adaptive solve: most iterations per "
          "step", 1, 10000),
    Param("simulation.solver.omega", "float", 1.0, "", "scale of every Jacobi correction "
          "Δp (over-relaxation omega of Macklin et al. 2014; under Chebyshev, Wang's "
          "under-relaxation gamma); above 1 over-relaxes", 0.0, 64.0, low_open=True),
    Param("simulation.solver.average", "bool", False, "", "divide each correction by the "
          "particle's constraint count n_i (its neighbours + 1), as Macklin et al. 2014 Eq. 11; "
          "omega then needs to be of the order of n_i"),
    Param("simulation.solver.warm_start", "bool", False, "", "start every step with one "
          "correction by the previous step's multipliers (the sum of its iterations' lambda, "
          "carried in particle order); costs a Δp pass; needs iterations >= 2 and no "
          "max_density_error"),
    Param("simulation.solver.chebyshev", "bool", False, "", "Chebyshev semi-iterative "
          "acceleration (Wang 2015); where an accelerated iteration grows the density error, "
          "the rest of that step runs plain and the frame's solver_fallbacks counts it"),
    Param("simulation.solver.rho", "float_or_auto", "auto", "", "Chebyshev: spectral radius "
          "estimate of the Jacobi iteration; \"auto\": per step, the largest residual ratio of "
          "the plain iterations before the first accelerated one (at most 0.95)", 0.0, 1.0,
          high_open=True),
    Param("simulation.solver.delay", "int", 1, "", "Chebyshev: plain iterations before the "
          "first accelerated one (rho = \"auto\" measures rho on them)", 1, 1000),
    Param("simulation.precision", "str", "float32", "", "floating-point precision of the state",
          choices=("float32", "float64")),
    Param("simulation.backend", "str", "auto", "", "where the stages run; auto takes a GPU if "
          "CuPy sees one; cpu is every core (Numba), numpy the reference on one",
          choices=("auto", "gpu", "cpu", "numpy")),
    Param("simulation.capacity", "int", None, "", "most particles the run holds at once "
          "(emitters add up to it; memory is allocated for it once); absent: the initial "
          "fluid plus what the emitters add over the run", 1, 2**31 - 1),
    Param("simulation.seed", "int", 0, "", "seed of the initial lattice jitter (1 % of spacing); "
          "0 = no jitter", 0, 2**63 - 1),
    # fluid
    Param("fluid.spacing", "float", 0.02, "m", "initial particle spacing s", 0.0, None,
          low_open=True),
    Param("fluid.rest_density", "float", 1000.0, "kg/m^3", "rest density rho0", 0.0, None,
          low_open=True),
    Param("fluid.smoothing_ratio", "float", 2.0, "", "smoothing radius h as a multiple of spacing",
          1.0, 4.0, low_open=True),
    Param("fluid.block[].min", "vec3", REQUIRED, "m", "lower corner of the box"),
    Param("fluid.block[].max", "vec3", REQUIRED, "m", "upper corner of the box"),
    Param("fluid.block[].velocity", "vec3", [0.0, 0.0, 0.0], "m/s", "initial velocity"),
    Param("fluid.sphere[].center", "vec3", REQUIRED, "m", "centre of the ball"),
    Param("fluid.sphere[].radius", "float", REQUIRED, "m", "radius of the ball", 0.0, None,
          low_open=True),
    Param("fluid.sphere[].velocity", "vec3", [0.0, 0.0, 0.0], "m/s", "initial velocity"),
    # physics
    Param("physics.gravity", "vec3", [0.0, -9.81, 0.0], "m/s^2", "gravitational acceleration"),
    Param("physics.relaxation", "float", 0.01, "", "constraint force mixing epsilon of E4, as a "
          "fraction of sum_k |grad C|^2 of a resting interior particle; larger is softer",
          0.0, None, low_open=True),
    Param("physics.tensile.k", "float", 0.1, "", "strength k of s_corr (E5), as the constraint "
          "value C it stands for", 0.0, 10.0),
    Param("physics.tensile.n", "int", 4, "", "exponent n of s_corr (E5)", 1, 16),
    Param("physics.tensile.dq", "float", 0.2, "", "|dq| of s_corr as a fraction of h (E5)",
          0.0, 1.0, low_open=True, high_open=True),
    Param("physics.vorticity.epsilon", "float", 0.0005, "m/s", "vorticity confinement strength "
          "(E7)", 0.0, None),
    Param("physics.viscosity.xsph", "float", 0.01, "", "XSPH viscosity coefficient c (E8)",
          0.0, 1.0),
    # domain
    Param("domain.min", "vec3", [0.0, 0.0, 0.0], "m", "lower corner of the tank"),
    Param("domain.max", "vec3", REQUIRED, "m", "upper corner of the tank"),
    Param("domain.restitution", "float", 0.0, "", "normal velocity kept (reflected) at a wall",
          0.0, 1.0),
    Param("domain.friction", "float", 0.0, "", "fraction of tangential velocity removed at a wall",
          0.0, 1.0),
    # obstacles
    Param("obstacle[].type", "str", REQUIRED, "", "shape of the obstacle",
          choices=("sphere", "box", "plane", "mesh")),
    Param("obstacle[].center", "vec3", None, "m", "sphere: centre"),
    Param("obstacle[].radius", "float", None, "m", "sphere: radius", 0.0, None, low_open=True),
    Param("obstacle[].min", "vec3", None, "m", "box: lower corner"),
    Param("obstacle[].max", "vec3", None, "m", "box: upper corner"),
    Param("obstacle[].point", "vec3", None, "m", "plane: a point on it"),
    Param("obstacle[].normal", "vec3", None, "", "plane: normal pointing to the fluid side"),
    # ---- mesh obstacles (pbfcli.mesh)
    Param("obstacle[].path", "str", None, "", "mesh: triangle mesh file (.obj, .stl, .ply; "
          "watertight), relative to the scene file"),
    Param("obstacle[].scale", "float", None, "", "mesh: uniform scale applied first "
          "(absent = 1)", 0.0, None, low_open=True),
    Param("obstacle[].rotate", "vec3", None, "deg", "mesh: rotation about x, then y, then z "
          "(fixed axes), after the scale (absent = none)"),
    Param("obstacle[].translate", "vec3", None, "m", "mesh: translation applied last "
          "(absent = none)"),
    # ---- end of mesh obstacles
    # ---- kinematic motion (pbfcli.motion): the same keys under each motion table
    *[param for prefix in ("obstacle[].motion", "domain.piston.motion")
      for param in _motion_params(prefix)],
    Param("domain.piston.face", "str", REQUIRED, "", "the face of the tank that moves",
          choices=("-x", "+x", "-y", "+y", "-z", "+z")),
    Param("domain.piston.position", "float", None, "m", "mean distance of the piston from its "
          "face (absent: the motion's largest displacement out of the tank plus h, so that the "
          "fixed face behind it never comes within reach of the fluid and adds no density)",
          0.0, None),
    # ---- end of motion
    # inflow and outflow (pbfcli.inflow)
    Param("emitter[].shape", "str", "disc", "", "shape of the inlet face",
          choices=("disc", "rectangle")),
    Param("emitter[].center", "vec3", REQUIRED, "m", "centre of the inlet face"),
    Param("emitter[].direction", "vec3", REQUIRED, "", "direction of the inflow (the face's "
          "normal; any length but zero)"),
    Param("emitter[].radius", "float", None, "m", "disc: radius of the inlet", 0.0, None,
          low_open=True),
    Param("emitter[].size", "vec2", None, "m", "rectangle: [width, height] of the inlet; width "
          "along the direction crossed with the world axis least aligned with it"),
    Param("emitter[].speed", "float", None, "m/s", "inflow speed along direction (give speed "
          "or rate)", 0.0, None, low_open=True),
    Param("emitter[].rate", "float", None, "m^3/s", "volume flow rate; sets the speed to rate "
          "/ (particles per layer x spacing^2) (give speed or rate)", 0.0, None,
          low_open=True),
    Param("emitter[].start", "float", 0.0, "s", "time the emission starts", 0.0, None),
    Param("emitter[].stop", "float", None, "s", "time the emission stops (absent: the end of "
          "the run)", 0.0, None, low_open=True),
    Param("sink[].min", "vec3", REQUIRED, "m", "lower corner of the box"),
    Param("sink[].max", "vec3", REQUIRED, "m", "upper corner of the box"),
    # output
    Param("output.path", "str", None, "", "trajectory file (default: the scene's name + .h5 "
          "in the current folder); -o overrides"),
    Param("output.fps", "float", 60.0, "1/s", "frames written per simulated second", 1e-6,
          10000.0),
    Param("output.fields", "fields", ["position", "velocity", "density"], "",
          "point fields written per frame (position is always written)",
          choices=("position", "velocity", "density")),
    # render
    Param("render.color_by", "str", "speed", "", "field that colours the particles",
          choices=("speed", "density", "none")),
    Param("render.size", "size2", [1280, 720], "px", "image size [width, height]"),
    Param("render.camera", "str", "iso", "", "camera placement that frames the domain",
          choices=("iso", "front", "side", "top")),
]}

OBSTACLE_KEYS = {"sphere": ("center", "radius"), "box": ("min", "max"), "plane": ("point", "normal"),
                 "mesh": ("path",)}
#: keys an obstacle of a type may take beyond those it needs (motion: every type)
OBSTACLE_OPTIONAL = {"mesh": ("scale", "rotate", "translate")}


def smoothing_radius(fluid: dict) -> float:
    """The smoothing radius h of K1 and K2 (m): ``spacing`` x ``smoothing_ratio`` of a resolved
    ``[fluid]`` table."""
    return fluid["spacing"] * fluid["smoothing_ratio"]


# --------------------------------------------------------------------------- loading

def read_document(path: str | Path) -> tuple[dict, str, str]:
    """Read a TOML or YAML scene file: (document, text, format). Errors are one line.

    A bare name that is no file here (``dam_break``) is the shipped example of that name. The
    file is UTF-8; a byte-order mark at its start (as some Windows editors write) is skipped.
    """
    path = scene_file(path)
    if path.is_dir():
        raise InputError(f"scene file {str(path)!r} is a folder, not a file")
    fmt = _format_of(path)
    try:
        if path.stat().st_size > MAX_SCENE_BYTES:
            raise InputError(f"scene file {str(path)!r} is larger than {MAX_SCENE_BYTES:,} "
                             "bytes; a scene is a few kilobytes")
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"scene file {str(path)!r} does not exist") from None
    except IsADirectoryError:
        raise InputError(f"scene file {str(path)!r} is a folder, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"scene file {str(path)!r} cannot be read: {exc}") from None
    return parse_document(text, fmt, str(path)), text, fmt


def _format_of(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return "toml"
    if suffix in (".yaml", ".yml"):
        return "yaml"
    raise InputError(f"scene file {str(path)!r}: suffix {suffix!r} is not allowed; "
                     "use .toml, .yaml or .yml")


#: most values a YAML scene may expand to with its aliases ("billion laughs" stop here)
MAX_YAML_NODES = 100_000
#: largest scene file read, in bytes
MAX_SCENE_BYTES = 1_000_000


class _StrictLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """YAML's safe loader (libyaml's parser where PyYAML has it: the pure-Python one takes
    seconds on a few hundred kilobytes of nesting) that refuses a key given twice in one
    mapping, as TOML does, and a document whose aliases expand to more than
    :data:`MAX_YAML_NODES` values."""

    def construct_document(self, node):
        sizes: dict[int, int] = {}

        def expanded(n, depth=0) -> int:  # the node count with every alias expanded
            if id(n) in sizes:
                return sizes[id(n)]
            if depth > 200:
                raise yaml.constructor.ConstructorError(None, None, "nested too deeply",
                                                        n.start_mark)
            children = n.value if isinstance(n.value, list) else []
            total = 1
            for child in children:
                for part in (child if isinstance(child, tuple) else (child,)):
                    total += expanded(part, depth + 1)
            sizes[id(n)] = total
            return total

        if expanded(node) > MAX_YAML_NODES:
            raise yaml.constructor.ConstructorError(
                None, None, f"the document expands to more than {MAX_YAML_NODES:,} values "
                "(aliases repeated inside aliases)", node.start_mark)
        return super().construct_document(node)

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:  # an unhashable key: construct_mapping says so below
                continue
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"duplicate key {key!r}", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


def parse_document(text: str, fmt: str, source: str = "<scene>") -> dict:
    """Parse scene text; malformed input gives one line with its line number. Text larger
    than :data:`MAX_SCENE_BYTES`, or with keys deeper or more numerous than a scene's
    (:mod:`pbfcli.scene_guard`), is refused before it is parsed."""
    check_size(text, MAX_SCENE_BYTES, source)
    if fmt == "toml":
        check_toml_keys(text, source)
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{source}: malformed TOML: {exc}") from None
        except RecursionError:
            raise InputError(f"{source}: malformed TOML: nested too deeply") from None
        except ValueError as exc:  # e.g. an integer of more digits than Python converts
            raise InputError(f"{source}: malformed TOML: {str(exc).split(';')[0]}") from None
    else:
        try:
            doc = yaml.load(text, Loader=_StrictLoader)
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown line"
            raise InputError(f"{source}: malformed YAML at {line}: {exc.problem or exc}") from None
        except yaml.reader.ReaderError as exc:  # a character YAML does not allow, at an offset
            code = exc.character if isinstance(exc.character, int) else ord(exc.character[:1] or " ")
            raise InputError(f"{source}: malformed YAML at character {exc.position + 1}: "
                             f"#x{code:04x}: {exc.reason}") from None
        except yaml.YAMLError as exc:
            raise InputError(f"{source}: malformed YAML: {exc}") from None
        except ValueError as exc:
            raise InputError(f"{source}: malformed YAML: {str(exc).split(';')[0]}") from None
        except RecursionError:
            raise InputError(f"{source}: malformed YAML: nested too deeply") from None
        if doc is None:
            doc = {}
    if not isinstance(doc, dict):
        raise InputError(f"{source}: a scene must be a table of sections, not "
                         f"{type(doc).__name__}")
    return doc


# --------------------------------------------------------------------------- overrides

_INDEX = re.compile(r"^(\w+)\[(\d+)\]$")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _split_key(key: str) -> list[str | int]:
    parts: list[str | int] = []
    for part in key.split("."):
        m = _INDEX.match(part)
        if m:
            parts.extend([m.group(1), int(m.group(2))])
        elif part.isdigit():
            parts.append(int(part))
        elif part:
            parts.append(part)
        else:
            raise InputError(f"--set {key!r}: empty key component")
    return parts


def parse_value(text: str) -> Any:
    """Type a --set value as TOML would (numbers, booleans, lists, quoted strings); else a string."""
    check_toml_keys(text, "--set")
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (ValueError, RecursionError):  # not a TOML value (or one Python cannot hold)
        return text


def apply_overrides(doc: dict, overrides: Iterable[str]) -> dict:
    """Return a copy of ``doc`` with each ``KEY=VALUE`` applied (``fluid.block.0.max=[1,1,1]``)."""
    doc = copy.deepcopy(doc)
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--set {item!r}: expected KEY=VALUE, e.g. fluid.spacing=0.05")
        _set_value(doc, _split_key(key), parse_value(raw.strip()), f"--set {key}")
    return doc


def _set_value(doc: dict, parts: list[str | int], value: Any, shown: str) -> None:
    """Set the key at ``parts`` of ``doc`` to ``value``, making the tables and list elements
    on the way (an index one past a list's end appends a table)."""
    node: Any = doc
    for i, part in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if isinstance(part, int):
            if not isinstance(node, list) or part > len(node):
                raise InputError(f"{shown}: index {part} is out of range "
                                 f"(the list has {len(node) if isinstance(node, list) else 0})")
            if part == len(node):
                node.append({})
            node = node[part]
        else:
            if not isinstance(node, dict):
                raise InputError(f"{shown}: {part!r} is not inside a table")
            if part not in node:
                node[part] = [] if isinstance(nxt, int) else {}
            node = node[part]
    last = parts[-1]
    if isinstance(last, int) or not isinstance(node, dict):
        raise InputError(f"{shown}: must name a key, not a list element")
    node[last] = value


def format_value(value: Any) -> str:
    """``value`` as a ``--set`` value: the TOML that :func:`parse_value` reads back as it
    (``0.02``, ``true``, ``"float64"``, ``[0.0, -9.81, 0.0]``, ``{type = "oscillate"}``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(int(value))
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, str):  # a TOML basic string: JSON's escapes, and DEL escaped too
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, dict):  # an inline table; a key that is no bare TOML key is quoted
        keys = [str(k) if _BARE_KEY.match(str(k)) else format_value(str(k)) for k in value]
        return "{" + ", ".join(f"{k} = {format_value(v)}"
                               for k, v in zip(keys, value.values())) + "}"
    raise InputError(f"{value!r}: not a scene value (numbers, true or false, strings, lists "
                     "and tables)")


def dotted_key(parts: Iterable[str | int]) -> str:
    """The ``--set`` key of a path: ``["fluid", "block", 0, "max"]`` -> ``fluid.block[0].max``."""
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def nested_values(values: dict[str, Any]) -> dict:
    """Dotted keys with their values (a sweep file's grid point) as the nested mapping of
    :meth:`Scene.with_values`: ``{"simulation.iterations": 4}`` -> ``{"simulation":
    {"iterations": 4}}``; an index (``fluid.block[0].max``) becomes an integer key."""
    out: dict = {}
    for key, value in values.items():
        parts = _split_key(key)
        node: Any = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"{key}: lies inside the value given to another key")
        node[parts[-1]] = value
    return out


# --------------------------------------------------------------------------- validation

def _display(path: str, indices: list[int]) -> str:
    out, it = path, iter(indices)
    while "[]" in out:
        out = out.replace("[]", f"[{next(it)}]", 1)
    return out


def _suggest(registry_path: str) -> str:
    parent = registry_path.rsplit(".", 1)[0] if "." in registry_path else ""
    siblings = [k for k in list(PARAMETERS) + list(SECTIONS)
                if (k.rsplit(".", 1)[0] if "." in k else "") == parent]
    close = difflib.get_close_matches(registry_path, siblings, n=1, cutoff=0.6)
    if close:
        return f"unknown key; did you mean {close[0].replace('[]', '')!r}?"
    allowed = sorted({k.rsplit(".", 1)[-1].replace("[]", "") for k in siblings})
    return "unknown key; allowed here: " + ", ".join(allowed)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(x: float | int) -> bool:
    """A finite number that a float holds (an integer of 400 digits does not)."""
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def _check_value(p: Param, value: Any, shown: str, source: str) -> Any:
    def fail(allowed: str | None = None):
        raise SceneError(shown, value, allowed or p.allowed(), source)

    if p.kind == "float_or_auto" and value == "auto":
        return "auto"
    if p.kind in ("float", "float_or_auto"):
        if not _is_number(value) or not _finite(value):
            fail()
        value = float(value)
    elif p.kind == "int":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            fail()
    elif p.kind == "bool":
        if not isinstance(value, bool):
            fail()
        return value
    elif p.kind == "str":
        if not isinstance(value, str) or (p.choices and value not in p.choices):
            fail()
        return value
    elif p.kind == "vec3":
        if (not isinstance(value, list) or len(value) != 3
                or not all(_is_number(x) and _finite(x) for x in value)):
            fail()
        return [float(x) for x in value]
    elif p.kind == "vec2":
        if (not isinstance(value, list) or len(value) != 2
                or not all(_is_number(x) and _finite(x) and x > 0 for x in value)):
            fail()
        return [float(x) for x in value]
    elif p.kind == "size2":
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) and MIN_IMAGE_SIDE <= x <= MAX_IMAGE_SIDE
                           for x in value)):
            fail()
        return list(value)
    elif p.kind == "floats":
        if (not isinstance(value, list) or not value
                or not all(_is_number(x) and _finite(x) for x in value)):
            fail()
        return [float(x) for x in value]
    elif p.kind == "vec3s":
        if (not isinstance(value, list) or not value or not all(
                isinstance(v, list) and len(v) == 3 and all(_is_number(x) and _finite(x)
                                                             for x in v) for v in value)):
            fail()
        return [[float(x) for x in v] for v in value]
    elif p.kind == "fields":
        if (not isinstance(value, list) or not all(isinstance(x, str) for x in value)
                or any(x not in p.choices for x in value)):
            fail()
        return list(dict.fromkeys(["position", *value]))
    if p.low is not None and (value < p.low or (p.low_open and value == p.low)):
        fail()
    if p.high is not None and (value > p.high or (p.high_open and value == p.high)):
        fail()
    return value


def _validate_table(table: Any, path: str, indices: list[int], source: str) -> dict:
    shown_path = _display(path, indices)
    if not isinstance(table, dict):
        raise SceneError(shown_path, table, "must be a table of keys", source)
    out: dict[str, Any] = {}
    for key, value in table.items():
        key = str(key)
        rpath = f"{path}.{key}" if path else key
        if "." in key or "[" in key or "]" in key:  # a quoted "fluid.spacing" is no path
            shown = _display(path, indices) + "." + key if path else key
            raise SceneError(shown, value, "unknown key (a key holds no dots or brackets: "
                             "write the table, e.g. [fluid] spacing = ...)", source)
        shown = _display(rpath, indices)
        if rpath + "[]" in SECTIONS:
            if isinstance(value, dict):  # YAML users may give one table for a list of one
                value = [value]
            if not isinstance(value, list):
                raise SceneError(shown, value, "must be a list of tables", source)
            out[key] = [_validate_table(item, rpath + "[]", indices + [i], source)
                        for i, item in enumerate(value)]
        elif rpath in SECTIONS:
            out[key] = _validate_table(value, rpath, indices, source)
        elif rpath in PARAMETERS:
            out[key] = _check_value(PARAMETERS[rpath], value, shown, source)
        else:
            raise SceneError(shown, value, _suggest(rpath), source)
    for p in PARAMETERS.values():
        parent, name = p.key.rsplit(".", 1)
        if parent != path or name in out:
            continue
        if p.default is REQUIRED:
            raise SceneError(_display(p.key, indices), None, "missing; required "
                             f"({p.description}: {p.allowed()})", source)
        if p.default is not None:
            out[name] = copy.deepcopy(p.default)
    return out


def validate_document(doc: dict, source: str = "<scene>") -> dict:
    """Check every key, type and range; return the resolved document (defaults filled in)."""
    resolved = _validate_table(doc, "", [], source)
    for name in ("simulation", "fluid", "physics", "output", "render"):
        if name not in resolved:
            resolved[name] = _validate_table({}, name, [], source)
    if "domain" not in resolved:
        raise SceneError("domain", None, "missing; required (the tank: [domain] with max = "
                         "[x, y, z])", source)
    _check_geometry(resolved, source)
    _check_piston(resolved, source)
    _check_magnitudes(resolved, source)
    _check_solver(resolved, source)
    if resolved.get("emitter") or resolved.get("sink"):
        check_inflow(resolved, source)
    return resolved


def _check_solver(doc: dict, source: str) -> None:
    """Solver options that cannot be stable together (measured, docs/accuracy.md)."""
    sim = doc["simulation"]
    if not (sim.get("solver") or {}).get("warm_start"):
        return
    if sim.get("max_density_error") is not None:
        raise SceneError("simulation.solver.warm_start", True, "cannot be combined with "
                         "simulation.max_density_error (the adaptive solve's quiet steps use no "
                         "iteration, and the warm start they hand on overshoots); use "
                         "simulation.solver.chebyshev there", source)
    if sim["iterations"] < 2:
        raise SceneError("simulation.solver.warm_start", True, "needs simulation.iterations "
                         f">= 2 (it is {sim['iterations']}): with one iteration the warm start "
                         "overshoots (energy grows)", source)


def _check_magnitudes(doc: dict, source: str) -> None:
    """Numbers the solver cannot hold: beyond the precision, kernels that overflow, runs of
    more steps than any machine finishes."""
    precision = doc["simulation"]["precision"]
    largest, tiny = float(np.finfo(precision).max), float(np.finfo(precision).tiny)

    def held(x) -> bool:  # a float the precision holds as a normal number (or zero)
        return not isinstance(x, float) or x == 0.0 or tiny <= abs(x) <= largest

    def walk(node, path):
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{path}.{key}" if path else key)
        elif isinstance(node, list):
            if not all(held(x) for x in node):
                raise SceneError(path, node, f"outside what {precision} holds ({tiny:.3g} to "
                                 f"{largest:.3g} in magnitude, or 0)", source)
            for i, value in enumerate(node):
                if isinstance(value, dict):
                    walk(value, f"{path}[{i}]")
        elif not held(node):
            raise SceneError(path, node, f"outside what {precision} holds ({tiny:.3g} to "
                             f"{largest:.3g} in magnitude, or 0)", source)

    walk(doc, "")
    fluid = doc["fluid"]
    h = smoothing_radius(fluid)
    try:  # K1 and K2's normalisations, 315 / (64 pi h^9) and 45 / (pi h^6)
        coefficients = (315.0 / (64.0 * math.pi * h**9), 45.0 / (math.pi * h**6))
    except (OverflowError, ZeroDivisionError):
        coefficients = (math.inf,)
    if not all(tiny < c < largest for c in coefficients):
        raise SceneError("fluid.spacing", fluid["spacing"], f"h = {h:.3g} m makes the kernel "
                         f"constant 315 / (64 pi h^9) leave {precision}'s range; use a spacing "
                         "between about 1e-4 m and 1e3 m", source)
    sim = doc["simulation"]
    if sim["dt"] == "auto":
        frames = sim["duration"] * doc["output"]["fps"]
        if frames > MAX_STEPS:
            raise SceneError("simulation.duration", sim["duration"], f"{frames:.3g} frames at "
                             f"output.fps; at most {MAX_STEPS:.0e}", source)
    elif sim.get("steps") is None:
        steps = sim["duration"] / sim["dt"] * sim["substeps"]
        if steps > MAX_STEPS:
            raise SceneError("simulation.duration", sim["duration"], f"{steps:.3g} steps of "
                             f"simulation.dt; at most {MAX_STEPS:.0e}", source)


def _check_geometry(doc: dict, source: str) -> None:
    dom = doc["domain"]
    lo, hi = dom["min"], dom["max"]
    for a in range(3):
        if not hi[a] > lo[a]:
            raise SceneError("domain.max", hi, f"must exceed domain.min = {lo} on every axis",
                             source)
    sim = doc["simulation"]
    if sim["dt"] == "auto" and sim.get("steps") is not None:
        raise SceneError("simulation.steps", sim["steps"], "cannot be combined with dt = "
                         "\"auto\" (steps of varying length); give simulation.duration", source)
    fluid = doc["fluid"]
    if not fluid.get("block") and not fluid.get("sphere") and not doc.get("emitter"):
        raise SceneError("fluid", None, "no fluid: give at least one [[fluid.block]], "
                         "[[fluid.sphere]] or [[emitter]]", source)
    for i, block in enumerate(fluid.get("block", [])):
        bmin, bmax = block["min"], block["max"]
        for a in range(3):
            if not bmax[a] > bmin[a]:
                raise SceneError(f"fluid.block[{i}].max", bmax,
                                 f"must exceed fluid.block[{i}].min = {bmin} on every axis", source)
        if any(bmin[a] < lo[a] for a in range(3)) or any(bmax[a] > hi[a] for a in range(3)):
            key = "min" if any(bmin[a] < lo[a] for a in range(3)) else "max"
            raise SceneError(f"fluid.block[{i}].{key}", block[key],
                             f"the block must lie inside the domain {lo} .. {hi}", source)
    for i, ball in enumerate(fluid.get("sphere", [])):
        c, r = ball["center"], ball["radius"]
        if any(c[a] - r < lo[a] or c[a] + r > hi[a] for a in range(3)):
            raise SceneError(f"fluid.sphere[{i}].center", c,
                             f"the ball (radius {r:g}) must lie inside the domain {lo} .. {hi}",
                             source)
    for i, obs in enumerate(doc.get("obstacle", [])):
        needed = OBSTACLE_KEYS[obs["type"]]
        for name in needed:
            if name not in obs:
                raise SceneError(f"obstacle[{i}].{name}", None,
                                 f"missing; a {obs['type']} obstacle needs "
                                 + " and ".join(needed), source)
        takes = needed + OBSTACLE_OPTIONAL.get(obs["type"], ()) + ("motion",)
        for name in obs:
            if name != "type" and name not in takes:
                raise SceneError(f"obstacle[{i}].{name}", obs[name],
                                 f"not a key of a {obs['type']} obstacle (it takes "
                                 + ", ".join(takes) + ")", source)
        if "motion" in obs:
            _check_motion(obs["motion"], f"obstacle[{i}].motion", source)
        if obs["type"] == "mesh":
            _check_mesh(obs, i, source)
        if obs["type"] == "box" and not all(obs["max"][a] > obs["min"][a] for a in range(3)):
            raise SceneError(f"obstacle[{i}].max", obs["max"],
                             f"must exceed obstacle[{i}].min on every axis", source)
        if obs["type"] == "plane" and math.sqrt(sum(x * x for x in obs["normal"])) < 1e-12:
            raise SceneError(f"obstacle[{i}].normal", obs["normal"], "must be a non-zero vector",
                             source)


def _check_motion(motion: dict, key: str, source: str) -> None:
    """The keys a motion type needs (and only those it takes); keyframes that make sense."""
    needed, optional = MOTION_KEYS[motion["type"]]
    for name in needed:
        if name not in motion:
            raise SceneError(f"{key}.{name}", None, f"missing; a {motion['type']} motion needs "
                             + ", ".join(needed), source)
    for name in motion:
        if name != "type" and name not in needed + optional:
            raise SceneError(f"{key}.{name}", motion[name], f"not a key of a {motion['type']} "
                             "motion (it takes " + ", ".join(needed + optional) + ")", source)
    if "axis" in motion and math.sqrt(sum(x * x for x in motion["axis"])) < 1e-12:
        raise SceneError(f"{key}.axis", motion["axis"], "must be a non-zero vector", source)
    if motion["type"] != "keyframes":
        return
    times = motion["times"]
    if any(b <= a for a, b in zip(times, times[1:])) or times[0] < 0:
        raise SceneError(f"{key}.times", times, "must be increasing, from 0 or later", source)
    if "positions" not in motion and "angles" not in motion:
        raise SceneError(key, None, "keyframes need positions or angles (or both)", source)
    for name in ("positions", "angles"):
        if name in motion and len(motion[name]) != len(times):
            raise SceneError(f"{key}.{name}", motion[name], f"must have one entry per key time "
                             f"({len(times)})", source)
    if "angles" in motion:
        for name in ("axis", "center"):
            if name not in motion:
                raise SceneError(f"{key}.{name}", None, "missing; keyframes with angles need "
                                 "axis and center", source)


def _check_mesh(obs: dict, i: int, source: str) -> None:
    """A mesh obstacle's file: there, readable, non-empty and watertight (pbfcli.mesh)."""
    load_mesh(resolve_mesh_path(obs["path"], source), f"obstacle[{i}].path", source)


def _check_piston(doc: dict, source: str) -> None:
    """The piston's motion keys and its travel: it must stay inside the tank."""
    piston = doc["domain"].get("piston")
    if piston is None:
        return
    if "motion" not in piston:
        raise SceneError("domain.piston.motion", None, "missing; a piston needs a motion "
                         "(e.g. motion = { type = \"oscillate\", axis = [1, 0, 0], "
                         "amplitude = 0.02, period = 1.0 })", source)
    _check_motion(piston["motion"], "domain.piston.motion", source)
    if piston["motion"]["type"] == "rotate":
        raise SceneError("domain.piston.motion.type", "rotate", "a piston translates: "
                         "oscillate or keyframes with positions", source)
    if piston["motion"].get("angles") is not None:
        raise SceneError("domain.piston.motion.angles", piston["motion"]["angles"],
                         "a piston translates: give positions, not angles", source)
    axis = "xyz".index(piston["face"][1])
    dom = doc["domain"]
    size = dom["max"][axis] - dom["min"][axis]
    travel = piston_travel(piston)
    position = piston_position(piston, smoothing_radius(doc["fluid"]))
    if position < travel[0] - 1e-12 or position + travel[1] > size:
        raise SceneError("domain.piston.position", position, f"the piston travels "
                         f"{travel[0]:g} m out of and {travel[1]:g} m into the tank from its "
                         f"mean position: it must stay within the tank's {size:g} m (position "
                         f">= {travel[0]:g})", source)


def piston_position(piston: dict, h: float) -> float:
    """The piston's mean distance from its face: as given, or its outward travel plus h."""
    if piston.get("position") is not None:
        return piston["position"]
    return piston_travel(piston)[0] + h


def piston_travel(piston: dict) -> tuple[float, float]:
    """(largest displacement out of the tank, largest into it) of a piston's motion, along its
    face's inward normal."""
    sign = 1.0 if piston["face"][0] == "-" else -1.0
    inward = [0.0, 0.0, 0.0]
    inward["xyz".index(piston["face"][1])] = sign
    motion = piston["motion"]
    if motion["type"] == "oscillate":
        axis = motion["axis"]
        along = abs(sum(a * b for a, b in zip(axis, inward))) / math.sqrt(sum(a * a for a in axis))
        return motion["amplitude"] * along, motion["amplitude"] * along
    shifts = [sum(a * b for a, b in zip(p, inward)) for p in motion.get("positions", [[0, 0, 0]])]
    return max(0.0, -min(shifts)), max(0.0, max(shifts))


# --------------------------------------------------------------------------- the scene object

@dataclass(frozen=True)
class Scene:
    """A validated scene: the document as given and as resolved (defaults filled in).

    ``overrides`` are the changes made to the text as given, in order, each as ``KEY=VALUE``:
    the ``--set`` strings as typed, and :meth:`with_values`' changes in the form
    :func:`format_value` writes, so that the text and its overrides rebuild the scene.
    ``document`` is the text's document with the overrides applied, before defaults.
    """

    resolved: dict
    given_text: str = ""
    given_format: str = "toml"
    source: str = "<scene>"
    overrides: tuple[str, ...] = field(default_factory=tuple)
    document: dict | None = field(default=None, compare=False, repr=False)

    def with_values(self, changes: dict) -> "Scene":
        """A new validated Scene with ``changes`` set, typed values in nested tables::

            scene.with_values({"simulation": {"iterations": 8}, "fluid": {"spacing": 0.03}})

        A table of the scene (``physics.vorticity``) is merged key by key, and made if the scene
        lacks it (``{}`` makes it with its defaults); an integer key picks an element of a list
        of tables, one past its end appends one (``{"fluid": {"block": {0: {"max": [...]}}}}``);
        any other value, a list of tables included, replaces what the key held (a tuple is
        taken as a list). Validation and its errors are those of ``--set``; the changes are
        recorded in :attr:`overrides`.
        """
        from dataclasses import replace

        doc = copy.deepcopy(self.document if self.document is not None else self.resolved)
        recorded = []
        for parts, value in _leaves(changes):
            shown = dotted_key(parts)
            if isinstance(value, dict) and not value and isinstance(_lookup(doc, parts), dict):
                continue  # a table the scene already has
            _set_value(doc, parts, _as_document_value(value), shown)
            recorded.append((shown, value))
        scene = _validated_scene(doc, self.given_text, self.given_format, self.source,
                                 self.overrides)
        return replace(scene, overrides=self.overrides + tuple(
            f"{key}={format_value(value)}" for key, value in recorded))

    def get(self, key: str, default: Any = None) -> Any:
        """Value of a dotted key of the resolved scene (``scene.get("fluid.spacing")``)."""
        return _lookup(self.resolved, _split_key(key), default)

    def enabled(self, section: str) -> bool:
        """Whether an optional section (``physics.vorticity``, ``obstacle``) is present."""
        value = self.get(section)
        return bool(value) if isinstance(value, list) else value is not None

    @property
    def name(self) -> str:
        return Path(self.source).stem if self.source and not self.source.startswith("<") \
            else "scene"

    def resolved_json(self) -> str:
        return json.dumps(self.resolved, sort_keys=True)


def _lookup(node: Any, parts: Iterable[str | int], default: Any = None) -> Any:
    """The value at ``parts`` of nested tables and lists, or ``default`` where there is none."""
    for part in parts:
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return default
    return node


def load_scene(path: str | Path, overrides: Iterable[str] = ()) -> Scene:
    """Load, override and validate a scene file (TOML or YAML), or a shipped example by name."""
    path = scene_file(path)
    doc, text, fmt = read_document(path)
    return scene_from_document(doc, text=text, fmt=fmt, source=str(path), overrides=overrides)


def scene_from_document(doc: dict, text: str = "", fmt: str = "toml", source: str = "<scene>",
                        overrides: Iterable[str] = ()) -> Scene:
    """Validate an already parsed document (a dict, as from TOML) into a :class:`Scene`."""
    overrides = tuple(overrides)
    try:
        doc = apply_overrides(doc, overrides)
    except RecursionError:
        raise InputError(f"{source}: the scene is nested too deeply") from None
    return _validated_scene(doc, text, fmt, source, overrides)


def _validated_scene(doc: dict, text: str, fmt: str, source: str,
                     overrides: tuple[str, ...]) -> Scene:
    """The :class:`Scene` of a document that its overrides are applied to."""
    try:
        resolved = validate_document(doc, source)
        if not text:
            text = json.dumps(doc)
            fmt = "json"
    except RecursionError:
        raise InputError(f"{source}: the scene is nested too deeply") from None
    return Scene(resolved=resolved, given_text=text, given_format=fmt, source=source,
                 overrides=overrides, document=doc)


def _as_document_value(value: Any) -> Any:
    """A copy of a typed value for a scene document: a tuple is taken as a list."""
    if isinstance(value, (list, tuple)):
        return [_as_document_value(v) for v in value]
    if isinstance(value, dict):
        return {k: _as_document_value(v) for k, v in value.items()}
    return copy.deepcopy(value)


def _leaves(changes: Any, path: str = "", parts: tuple = ()):
    """(path parts, value) of every value of :meth:`Scene.with_values`' nested ``changes``;
    ``path`` is the registry path of the table they are in."""
    from .errors import toml_value

    if not isinstance(changes, dict):
        raise InputError(f"{dotted_key(parts) or 'changes'} = {toml_value(changes)}: a table of "
                         "keys and values, e.g. {\"fluid\": {\"spacing\": 0.02}}")
    for key, value in changes.items():
        if not isinstance(key, str):
            shown = dotted_key(parts + (key,)) if isinstance(key, int) else repr(key)
            raise InputError(f"{shown}: a key is a string (an integer only picks an element of "
                             "a list of tables)")
        here = parts + (key,)
        rpath = f"{path}.{key}" if path else key
        if isinstance(value, dict) and value and rpath in SECTIONS:
            yield from _leaves(value, rpath, here)
        elif (isinstance(value, dict) and value and rpath + "[]" in SECTIONS
              and all(isinstance(i, int) and not isinstance(i, bool) for i in value)):
            for index, element in value.items():
                if isinstance(element, dict):
                    yield from _leaves(element, rpath + "[]", here + (index,))
                else:
                    yield here + (index,), element
        else:
            yield here, value


def loads_scene(text: str, fmt: str = "toml", overrides: Iterable[str] = ()) -> Scene:
    """Parse and validate scene text (handy in notebooks and tests)."""
    return scene_from_document(parse_document(text, fmt), text=text, fmt=fmt, overrides=overrides)


def parameter_table() -> str:
    """The scene reference as a Markdown table, generated from the registry."""
    rows = ["| key | type | default | unit | allowed | meaning |",
            "| --- | --- | --- | --- | --- | --- |"]
    for p in PARAMETERS.values():
        if p.default is REQUIRED:
            default = "required"
        elif p.default is None:
            default = "absent"
        else:
            default = f"`{json.dumps(p.default)}`"
        rows.append(f"| `{p.key.replace('[]', '[i]')}` | {p.kind} | {default} | {p.unit} | "
                    f"{p.allowed()} | {p.description} |")
    sections = ["| section | list | meaning |", "| --- | --- | --- |"]
    for s in SECTIONS.values():
        sections.append(f"| `[{'[' if s.array else ''}{s.key.replace('[]', '')}"
                        f"{']' if s.array else ''}]` | {'yes' if s.array else 'no'} | "
                        f"{s.description}{' (absent = off)' if s.enables else ''} |")
    return "\n".join(sections) + "\n\n" + "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover
    print(parameter_table())

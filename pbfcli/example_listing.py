"""What ``pbf examples`` prints: the shipped scenes and sweep files, a line each.

It loads each scene and counts its particles as a run does, so it stands above the run; the
by-name lookup of the shipped files, which scene loading uses, is :mod:`pbfcli.examples`.
"""

from __future__ import annotations

from .examples import describe, list_examples
from .extras import MissingDependency
from .lattice import estimate_particle_count
from .run import particle_count
from .scene import load_scene


def format_examples() -> str:
    """The shipped scenes and sweep files, a line each: name, particles of the first frame as
    :func:`pbfcli.run.particle_count` counts them (obstacles and sinks have taken theirs), and
    what it shows."""
    lines = ["scenes (pbf run NAME; pbf examples NAME > my.toml to edit a copy):"]
    for name, path in list_examples("scene").items():
        scene = load_scene(path)
        try:
            count = f"{particle_count(scene):>8,}"  # as `pbf validate` counts them
        except MissingDependency as exc:  # a mesh without trimesh: the lattice, before it
            count = f"~{estimate_particle_count(scene):>7,}"
            name_extra = f" (needs pbfcli[{exc.extra}])"
        else:
            name_extra = ""
        lines.append(f"  {name:<18} {count} particles  {describe(path)}{name_extra}")
    sweeps = list_examples("sweep")
    if sweeps:
        lines.append("sweeps (pbf sweep NAME):")
        lines += [f"  {name:<18} {describe(path)}" for name, path in sweeps.items()]
    return "\n".join(lines)

"""The scene's obstacles drawn as solid shapes (a plane as its cut through the domain, a mesh
from its file) and a moving piston as a translucent plate; the moving ones placed per frame."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..mesh import load_mesh, resolve_mesh_path
from ..motion import Motion
from ..scene import piston_position, smoothing_radius
from .style import OBSTACLE


def add_obstacles(plotter, pv, scene: dict, lo, hi, scene_source: str = "") -> list[tuple]:
    """Draw the obstacles and the piston of ``scene`` in the domain [lo, hi]; the (actor,
    :class:`pbfcli.motion.Motion`) of each one that moves. ``scene_source``: the scene file's
    path, which mesh obstacles' paths are relative to."""
    moving: list[tuple] = []
    for ob in scene.get("obstacle", []) or []:
        shape = obstacle_mesh(pv, ob, lo, hi, scene_source)
        if shape is None:
            continue
        mesh, style = shape
        actor = plotter.add_mesh(mesh, **style)
        if "motion" in ob:
            _track(moving, actor, ob["motion"], lo)
    piston = (scene.get("domain") or {}).get("piston")
    if piston and "motion" in piston:  # the moving face: a translucent plate
        actor = _add_piston(plotter, pv, scene, piston, lo, hi)
        _track(moving, actor, piston["motion"], lo)
    return moving


def obstacle_mesh(pv, ob: dict, lo, hi, scene_source: str = ""):
    """The obstacle table ``ob`` as (PyVista mesh, add_mesh style), or None where nothing is
    drawn (an unknown type, a plane that misses the domain, a mesh file not readable here)."""
    bounds = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
    kind = ob.get("type")
    style = dict(color=OBSTACLE, smooth_shading=True, specular=0.3, specular_power=20,
                 ambient=0.5, diffuse=0.6, reset_camera=False)
    if kind == "sphere":
        mesh = pv.Sphere(radius=float(ob["radius"]), center=ob["center"],
                         theta_resolution=64, phi_resolution=48)
    elif kind == "box":
        b = np.asarray(ob["min"], float), np.asarray(ob["max"], float)
        mesh = pv.Box(bounds=(b[0][0], b[1][0], b[0][1], b[1][1], b[0][2], b[1][2]))
        style["smooth_shading"] = False
    elif kind == "mesh":
        mesh = _mesh_obstacle(pv, ob, scene_source)
        if mesh is None:
            return None
    elif kind == "plane":
        big = 4.0 * float(np.linalg.norm(hi - lo))
        plane = pv.Plane(center=ob["point"], direction=ob["normal"], i_size=big,
                         j_size=big, i_resolution=1, j_resolution=1)
        mesh = plane.clip_box(bounds, invert=False).extract_surface(
            algorithm="dataset_surface")
        if mesh.n_points == 0:
            return None
        style.update(opacity=0.55, smooth_shading=False)
    else:
        return None
    return mesh, style


def _mesh_obstacle(pv, ob: dict, scene_source: str):
    """A mesh obstacle as PyVista's PolyData, transformed as the scene says (None: its
    file cannot be read here; the frames are drawn without it)."""
    try:
        tri = load_mesh(resolve_mesh_path(ob["path"], scene_source), "obstacle.path",
                        scene_source, ob.get("scale", 1.0),
                        ob.get("rotate", (0.0, 0.0, 0.0)), ob.get("translate", (0.0, 0.0, 0.0)))
    except (InputError, OSError):
        return None
    faces = np.hstack([np.full((len(tri.faces), 1), 3), tri.faces]).reshape(-1)
    return pv.PolyData(np.asarray(tri.vertices, dtype=np.float64), faces)


def _add_piston(plotter, pv, scene: dict, piston: dict, lo, hi):
    """Draw the piston's plate where it starts; its actor."""
    axis = "xyz".index(piston["face"][1])
    lower = piston["face"][0] == "-"
    fluid = scene.get("fluid") or {}
    # a file's resolved scene holds both; the defaults stand in for a scene that lacks them
    h = smoothing_radius({"spacing": 0.02, "smoothing_ratio": 2.0, **fluid})
    position = piston_position(piston, h)
    centre = (lo + hi) / 2
    centre[axis] = lo[axis] + position if lower else hi[axis] - position
    normal = np.zeros(3)
    normal[axis] = 1.0
    sizes = [hi[a] - lo[a] for a in range(3) if a != axis]
    plate = pv.Plane(center=centre, direction=normal, i_size=sizes[1], j_size=sizes[0],
                     i_resolution=1, j_resolution=1)
    return plotter.add_mesh(plate, color=OBSTACLE, opacity=0.7, ambient=0.5, diffuse=0.6,
                            reset_camera=False)


def _track(moving: list, actor, motion_table: dict, lo) -> None:
    """Add (actor, its motion) to ``moving``."""
    try:  # the scene as resolved in the file; one that is not understood stays put
        moving.append((actor, Motion.from_table(motion_table, lo)))
    except (KeyError, TypeError, ValueError):
        pass


def place_moving(moving: list, lo, time_s: float) -> None:
    """Put each (actor, motion) of ``moving`` where its motion has it at ``time_s`` (world
    coordinates: the motion's pose is in solver coordinates, origin = ``lo``, domain.min)."""
    for actor, motion in moving:
        pose = motion.pose(time_s)
        matrix = np.eye(4)
        matrix[:3, :3] = pose.rotation
        matrix[:3, 3] = pose.translation + lo - pose.rotation @ lo
        actor.user_matrix = matrix

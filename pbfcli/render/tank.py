"""The tank drawn around the fluid: the domain's twelve edges, its floor with a faint grid, and
a ruler in metres along the floor's edge nearest the viewer."""

from __future__ import annotations

import math

import numpy as np

from .camera import View, unit
from .steps import metres_label, nice_ceiling, ruler_step
from .style import EDGES, FLOOR, GRID, TEXT, font_size

RULER_LABEL_SPACING = 5  # ruler labels at least this many font heights apart


def add_tank(plotter, pv, lo, hi, up, floor_gap: float, height: int) -> float:
    """Draw the domain box [lo, hi]'s edges and its floor ``floor_gap`` (m) below the domain's
    floor, in an image ``height`` pixels high; the floor's level along the vertical axis."""
    bounds = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
    plotter.add_mesh(pv.Box(bounds=bounds).outline(), color=EDGES, lighting=False, opacity=0.85,
                     line_width=max(1.0, height / 480), reset_camera=False)
    # The floor, the face of the box that faces up, with a faint grid of a nice step (0.1 m
    # for a 1-2 m tank) for a sense of scale: cells of a rectilinear grid, edges shown.
    vertical = int(np.argmax(np.abs(up)))
    a, b = (i for i in range(3) if i != vertical)
    step = nice_ceiling(max(hi[a] - lo[a], hi[b] - lo[b]) / 16)
    coords = [None, None, None]
    for i in (a, b):
        inner = step * np.arange(math.floor(lo[i] / step + 1e-6) + 1,
                                 math.ceil(hi[i] / step - 1e-6))
        coords[i] = np.concatenate([[lo[i]], inner, [hi[i]]])
    gap = floor_gap * np.sign(up[vertical])
    coords[vertical] = [(lo[vertical] if up[vertical] > 0 else hi[vertical]) - gap]
    floor = pv.RectilinearGrid(*coords).extract_surface(algorithm="dataset_surface")
    plotter.add_mesh(floor, color=FLOOR, ambient=0.35, diffuse=0.65, specular=0.0,
                     show_edges=True, edge_color=GRID, line_width=1.0, reset_camera=False)
    return float(coords[vertical][0])


def add_ruler(plotter, pv, lo, hi, up, view: View, floor_gap: float,
              height: int) -> tuple[tuple[str, ...], np.ndarray]:
    """A ruler in metres along the floor's edge nearest the viewer, across the image: ticks at a
    round step from the domain's corner, labelled (the last with its unit). Returns the labels
    and the points [n, 3] where each label's tick meets the ruler."""
    direction = unit(np.subtract(view.position, view.focal_point))
    view_up = np.asarray(view.view_up, float)
    right = np.cross(-direction, view_up)
    vertical = int(np.argmax(np.abs(up)))
    horizontal = [i for i in range(3) if i != vertical]
    a = max(horizontal, key=lambda i: abs(right[i]))
    b = next(i for i in horizontal if i != a)
    toward = direction - view_up  # the floor edge toward the viewer, lower in the image
    base = np.where(up > 0, lo, hi).astype(float)
    base[b] = hi[b] if toward[b] > 0 else lo[b]
    base[vertical] = (lo if up[vertical] > 0 else hi)[vertical] \
        - floor_gap * np.sign(up[vertical])
    length = hi[a] - lo[a]
    # labels at least RULER_LABEL_SPACING fonts apart across the image
    font = font_size(height, 0.024)
    across = length * view.pixels_per_metre(height)
    labels_fit = max(1, int(across / (RULER_LABEL_SPACING * font)))
    step = ruler_step(length / min(5, labels_fit))
    n = int(math.floor(length / step + 1e-6))
    tick = 0.025 * float(np.max(hi - lo))
    down = -np.sign(up[vertical]) * np.eye(3)[vertical]
    if view.parallel_scale is not None and abs(np.dot(down, direction)) > 0.9:
        down = -view_up  # the top view: ticks point down the image
    start = lo[a] if right[a] > 0 else hi[a]
    sign = 1.0 if right[a] > 0 else -1.0
    points, lines, labels = [], [], []
    for i in range(n + 1):
        p = base.copy()
        p[a] = start + sign * i * step
        points += [p, p + tick * down]
        lines += [2, 2 * i, 2 * i + 1]
        labels.append(metres_label(i * step, step) + (" m" if i == n else ""))
    ruler = pv.PolyData(np.array(points), lines=lines)
    end = base.copy()
    end[a] = start + sign * n * step
    ruler = ruler.merge(pv.Line(base, end))
    plotter.add_mesh(ruler, color=TEXT, lighting=False, line_width=max(1.0, height / 360),
                     reset_camera=False)
    label_at = np.array(points[1::2]) + 0.6 * tick * down
    plotter.add_point_labels(
        label_at, labels, font_size=font, text_color=TEXT, bold=False,
        shape=None, show_points=False, always_visible=True, reset_camera=False,
        justification_horizontal="center", justification_vertical="top")
    return tuple(labels), np.array(points[0::2])

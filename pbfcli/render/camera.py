"""The camera that frames the domain: ``iso`` (a perspective), ``front``, ``side`` and ``top``
(orthographic), fitted into the part of the image the domain fills."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CAMERAS = ("iso", "front", "side", "top")
ORTHOGRAPHIC = ("front", "side", "top")  # engineering views; iso is a perspective
ISO_VIEW = (1.0, 0.30, 0.50)  # the iso camera's direction: parts front, side and up


@dataclass(frozen=True)
class View:
    """The camera: position, focal point, view-up, view angle and window centre."""

    position: tuple[float, float, float]
    focal_point: tuple[float, float, float]
    view_up: tuple[float, float, float]
    view_angle: float
    window_center: tuple[float, float]
    parallel_scale: float | None = None  # orthographic: half the image height in metres

    def pixels_per_metre(self, height: int) -> float:
        """Image pixels per metre at the focal point (everywhere, for an orthographic view)."""
        if self.parallel_scale is not None:
            return (height / 2) / self.parallel_scale
        dist = float(np.linalg.norm(np.subtract(self.position, self.focal_point)))
        return (height / 2) / (dist * math.tan(math.radians(self.view_angle) / 2))


def unit(v) -> np.ndarray:
    """``v`` scaled to length 1 (a zero vector as it is)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def scene_up(scene: dict) -> np.ndarray:
    """Up: against gravity, else +y."""
    g = np.asarray(scene.get("physics", {}).get("gravity", [0.0, -9.81, 0.0]), dtype=np.float64)
    return unit(-g) if np.linalg.norm(g) > 0 else np.array([0.0, 1.0, 0.0])


def frame_domain(lo, hi, up, camera: str, aspect: float, box=(-0.94, 0.94, -0.92, 0.84),
                 view_angle: float = 24.0) -> View:
    """A camera that fits the domain box [lo, hi] into ``box`` (NDC x0, x1, y0, y1).

    ``front`` looks along the narrowest horizontal axis of the domain, ``side`` along the other,
    ``top`` down against ``up``, ``iso`` from the front, a little from the side and above.
    ``front``, ``side`` and ``top`` are orthographic (parallel projection: an engineering view,
    to scale everywhere in the image), ``iso`` is a perspective.
    PyVista's ``reset_camera`` fits a bounding sphere into the whole window; this fits the box's
    eight corners into a part of it (the colour bar keeps the rest), through an off-centre window.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre, ext = (lo + hi) / 2, np.maximum(hi - lo, 1e-9)
    up = unit(up)
    vertical = int(np.argmax(np.abs(up)))
    horizontal = [i for i in range(3) if i != vertical]
    thin = min(horizontal, key=lambda i: (ext[i], -i))  # a tie: look along z, x to the right
    wide = next(i for i in horizontal if i != thin)
    axes = np.eye(3)
    front = unit(axes[thin] - up * np.dot(axes[thin], up))
    side = unit(axes[wide] - up * np.dot(axes[wide], up))
    direction = {"front": front, "side": side, "top": up,
                 "iso": unit(ISO_VIEW[0] * front + ISO_VIEW[1] * side + ISO_VIEW[2] * up)}[camera]
    view_up = -front if camera == "top" else up
    view_up = unit(view_up - direction * np.dot(view_up, direction))
    right = np.cross(-direction, view_up)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])]) - centre
    xr, yu, zd = corners @ right, corners @ view_up, corners @ direction
    ax, ay = (box[1] - box[0]) / 2, (box[3] - box[2]) / 2
    if camera in ORTHOGRAPHIC:
        # half the image height in metres that fits the projected corners into the box
        scale = max((xr.max() - xr.min()) / (2 * ax * aspect), (yu.max() - yu.min()) / (2 * ay))
        scale = max(scale, 1e-9)
        nx, ny = xr / (scale * aspect), yu / scale
        cx = (box[0] + box[1]) / 2 - (nx.max() + nx.min()) / 2
        cy = (box[2] + box[3]) / 2 - (ny.max() + ny.min()) / 2
        dist = float(np.max(zd)) + float(np.linalg.norm(ext))
        return View(tuple(centre + direction * dist), tuple(centre), tuple(view_up), view_angle,
                    (float(cx), float(cy)), float(scale))
    tan_v = math.tan(math.radians(view_angle) / 2)
    tan_h = tan_v * aspect
    dist = float(np.max(np.maximum(zd + np.abs(xr) / (ax * tan_h),
                                   zd + np.abs(yu) / (ay * tan_v))))
    dist = max(dist, float(np.max(zd)) + 1e-3 * float(np.linalg.norm(ext)))
    depth = dist - zd
    nx, ny = xr / (depth * tan_h), yu / (depth * tan_v)
    # Fill the box: shrink the view angle to the projected extent, then centre it in the box.
    scale = max((nx.max() - nx.min()) / (2 * ax), (ny.max() - ny.min()) / (2 * ay))
    tan_v *= scale
    angle = 2 * math.degrees(math.atan(tan_v))
    nx, ny = nx / scale, ny / scale
    cx = (box[0] + box[1]) / 2 - (nx.max() + nx.min()) / 2
    cy = (box[2] + box[3]) / 2 - (ny.max() + ny.min()) / 2
    return View(tuple(centre + direction * dist), tuple(centre), tuple(view_up), angle,
                (float(cx), float(cy)))


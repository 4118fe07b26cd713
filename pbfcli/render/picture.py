"""Building the picture: an offscreen PyVista scene of one trajectory that draws one frame at a
time.

Particles are points rendered as lit spheres (VTK's sphere impostors), coloured through a lookup
table with a labelled scalar bar (:mod:`.coloring`), or the fluid's reconstructed surface; around
them the tank (:mod:`.tank`) and the obstacles (:mod:`.obstacles`); the simulated time in the
top left corner, a caption in the top right; the camera of :mod:`.camera`.
"""

from __future__ import annotations

import math

import numpy as np

from .camera import frame_domain, scene_up
from .coloring import Coloring
from .obstacles import add_obstacles, place_moving
from .offscreen import check_opengl, pyvista
from .style import (BACKGROUND_BOTTOM, BACKGROUND_TOP, BENEATH_OPACITY, BENEATH_SCALE, CAPTION,
                    FILL_LIGHT, KEY_LIGHT, SKY_BOTTOM, SKY_TOP, TEXT, WATER, font_size)
from .tank import add_ruler, add_tank

SPHERE_SCALE = 1.4  # sphere diameter / particle spacing, at the domain centre


class FrameRenderer:
    """An offscreen PyVista scene of one trajectory: draw(positions, values, time) -> RGB image.

    Build it once, then draw each frame; the particle buffers are reused between frames.
    ``surface=True`` draws the fluid's reconstructed surface (handed to :meth:`draw` per frame)
    instead of the particles, or over them with ``particles_beneath=True`` (the surface then
    translucent, the particles smaller). ``plotter`` is the :class:`pyvista.Plotter`, for
    anything more.
    """

    def __init__(self, scene: dict, n_particles: int, size, camera: str = "iso",
                 coloring: Coloring | None = None, caption: str = "", surface: bool = False,
                 particles_beneath: bool = False, scene_source: str = ""):
        """``scene_source``: the scene file's path, which mesh obstacles' paths are relative
        to."""
        check_opengl()
        self.scene_source = scene_source
        pv = pyvista()
        self.scene, self.size = scene, (int(size[0]), int(size[1]))
        self.coloring = coloring or Coloring("none")
        self.surface_mode = bool(surface)
        self.show_particles = not surface or particles_beneath
        w, h = self.size
        dom = scene.get("domain", {})
        self.lo = np.asarray(dom.get("min", [0, 0, 0]), float)
        self.hi = np.asarray(dom.get("max", [1, 1, 1]), float)
        self.up = scene_up(scene)
        self.spacing = float(scene.get("fluid", {}).get("spacing", 0.02))
        colored = self.coloring.name != "none"
        # the image part the domain fills: the colour bar on the right, the ruler below
        box = (-0.94, 0.66, -0.80, 0.84) if colored else (-0.94, 0.94, -0.80, 0.84)
        self.view = frame_domain(self.lo, self.hi, self.up, camera, w / h, box=box)

        self.plotter = self._new_plotter(pv)
        self.floor_level = add_tank(self.plotter, pv, self.lo, self.hi, self.up, self.floor_gap,
                                    h)
        self.ruler_labels, self.ruler_ticks = add_ruler(self.plotter, pv, self.lo, self.hi,
                                                        self.up, self.view, self.floor_gap, h)
        # (actor, motion) of the obstacles drawn where they are
        self._moving = add_obstacles(self.plotter, pv, scene, self.lo, self.hi, scene_source)

        # The particles start at the domain centre, so that the clipping range PyVista derives
        # from the scene's bounds below is the domain's.
        centre = np.float32((self.lo + self.hi) / 2)
        # (one at least: PyVista draws no empty mesh, and frames of emitters and sinks resize
        # the cloud to their own count, none included)
        self.cloud = pv.PolyData(np.tile(centre, (max(1, n_particles), 1)))
        bar_args = self._bar_args() if colored else None
        if self.show_particles:
            self._add_particles(pv, bar_args if not self.surface_mode else None)
        if self.surface_mode:
            self._add_surface(pv, centre, bar_args)
        if colored:
            self._style_scalar_bar()
        self._add_texts(caption)
        self._aim_camera()
        # PyVista's render() does nothing before a plotter's first show() or screenshot(); this
        # first screenshot also compiles the shaders now rather than in the first frame.
        self.plotter.screenshot(return_img=False)

    def _new_plotter(self, pv):
        """The offscreen plotter with its lights and background."""
        w, h = self.size
        # No MSAA and no FXAA: either costs more than the whole frame on llvmpipe.
        pl = pv.Plotter(off_screen=True, window_size=[w, h], lighting="none", line_smoothing=True)
        pl.disable_anti_aliasing()
        # One key light from the upper left of the camera, as a studio shot (and cheaper per
        # sphere fragment on llvmpipe than PyVista's light kit of five).
        pl.add_light(pv.Light(position=KEY_LIGHT, light_type="camera light"))
        if self.surface_mode:
            # a dim fill from the lower right, so the shadowed side of a wave is not black
            pl.add_light(pv.Light(position=FILL_LIGHT, light_type="camera light",
                                  intensity=0.35))
            pl.set_background(SKY_BOTTOM, top=SKY_TOP)
        else:
            pl.set_background(BACKGROUND_BOTTOM, top=BACKGROUND_TOP)
        return pl

    def _bar_args(self) -> dict:
        """PyVista's scalar bar arguments: on the right, labelled with the decimals the range
        needs."""
        lo_c, hi_c = self.coloring.range
        span = hi_c - lo_c
        digits = max(0, min(4, 1 - int(math.floor(math.log10(span / 4))) if span > 0 else 2))
        return dict(
            title=self.coloring.label, n_labels=5, fmt=f"%.{digits}f", vertical=True,
            position_x=0.865, position_y=0.16, width=0.12, height=0.66, color=TEXT,
            title_font_size=self._font(0.026), label_font_size=self._font(0.022),
            unconstrained_font_size=True)

    def _add_particles(self, pv, bar_args: dict | None) -> None:
        """The particle cloud as lit spheres, smaller beneath a surface."""
        style = dict(render_points_as_spheres=True, point_size=self.point_size(),
                     ambient=0.42, diffuse=0.62, specular=0.38, specular_power=36,
                     reset_camera=False,
                     interpolate_before_map=False)  # one colour per point: no texture
        if self.surface_mode:  # beneath a translucent surface: the particles, smaller
            style["point_size"] = max(2.0, BENEATH_SCALE * style["point_size"])
        self._colour(pv, style, self.cloud, bar_args)
        particles = self.plotter.add_mesh(self.cloud, **style)
        particles.prop.specular_color = (1.0, 1.0, 1.0)  # a white highlight, any colour

    def _add_surface(self, pv, centre, bar_args: dict | None) -> None:
        """The surface mesh, a placeholder triangle at ``centre`` until the first frame's mesh
        replaces it; translucent over particles."""
        self.mesh = pv.PolyData(np.tile(centre, (3, 1)) + np.eye(3, dtype=np.float32) * 1e-6,
                                faces=[3, 0, 1, 2])
        self.mesh.point_data["Normals"] = np.tile(np.float32(self.up), (3, 1))
        style = dict(smooth_shading=True, ambient=0.18, diffuse=0.70, specular=0.75,
                     specular_power=70, reset_camera=False,
                     opacity=BENEATH_OPACITY if self.show_particles else 1.0)
        self._colour(pv, style, self.mesh, bar_args)
        self.surface_actor = self.plotter.add_mesh(self.mesh, **style)
        self.surface_actor.prop.specular_color = (1.0, 1.0, 1.0)

    def _style_scalar_bar(self) -> None:
        """What add_scalar_bar does not set: a slim bar, its title above, left, bold."""
        bar = self.plotter.scalar_bar
        bar.SetBarRatio(0.22)
        bar.SetTextPositionToSucceedScalarBar()
        bar.SetVerticalTitleSeparation(max(4, self._font(0.012)))
        bar.GetTitleTextProperty().SetJustificationToLeft()
        bar.GetTitleTextProperty().SetBold(True)

    def _add_texts(self, caption: str) -> None:
        """The time in the top left corner; the caption, if any, in the top right, above the
        colour bar (the bottom of the image is the ruler's)."""
        w, h = self.size
        margin = int(0.025 * h)
        self.time_text = self.plotter.add_text("", position=(margin, h - margin), color=TEXT)
        self.time_text.prop.font_size = self._font(0.040)
        self.time_text.prop.bold = True
        self.time_text.prop.justification_vertical = "top"
        if caption:
            text = self.plotter.add_text(caption, position=(w - margin, h - margin),
                                         color=TEXT if self.surface_mode else CAPTION)
            text.prop.justification_horizontal = "right"
            text.prop.justification_vertical = "top"
            text.prop.font_size = self._font(0.022)

    def _aim_camera(self) -> None:
        """Put the plotter's camera where :attr:`view` says."""
        pl, view = self.plotter, self.view
        pl.camera_position = [view.position, view.focal_point, view.view_up]
        pl.camera.view_angle = view.view_angle
        if view.parallel_scale is not None:
            pl.camera.parallel_projection = True
            pl.camera.parallel_scale = view.parallel_scale
        # PyVista has no window centre; VTK's shifts the image the other way.
        pl.camera.SetWindowCenter(*(-c for c in view.window_center))

    def _colour(self, pv, style: dict, mesh, bar_args) -> None:
        """Colour ``mesh`` by this renderer's field through its lookup table, or water blue."""
        if self.coloring.name == "none":
            style.update(color=WATER)
            return
        mesh[self.coloring.name] = np.zeros(mesh.n_points, dtype=np.float32)
        style.update(scalars=self.coloring.name, show_scalar_bar=bar_args is not None,
                     cmap=pv.LookupTable(values=self.coloring.table(),
                                         scalar_range=self.coloring.range))
        if bar_args is not None:
            style["scalar_bar_args"] = bar_args

    def _font(self, fraction: float) -> int:
        return font_size(self.size[1], fraction)

    @property
    def floor_gap(self) -> float:
        """How far (m) the floor is drawn below the domain's floor: a particle resting on the
        floor is a sphere of radius SPHERE_SCALE x spacing / 2 around a centre half a spacing
        up, and a surface lies on the floor; drawn lower, the floor cuts neither."""
        return (SPHERE_SCALE / 2 if self.show_particles else 0.25) * self.spacing

    def _place_moving(self, time_s: float) -> None:
        """Put each moving obstacle where its motion has it at ``time_s``."""
        place_moving(self._moving, self.lo, time_s)

    def point_size(self) -> float:
        """Sphere diameter in pixels: a little over the particle spacing, at the domain centre."""
        per_metre = self.view.pixels_per_metre(self.size[1])
        return float(max(2.0, SPHERE_SCALE * self.spacing * per_metre))

    def draw(self, positions, values=None, time_s: float | None = None,
             surface=None) -> np.ndarray:
        """Render one frame; the image as uint8 [height, width, 3], rows from the top.

        ``surface``: the frame's surface mesh (a renderer built with ``surface=True``), its
        colour field, if any, as point data of the colour field's name."""
        if self.show_particles:
            if len(positions) != self.cloud.n_points:  # emitters and sinks change the count
                self._resize_cloud(len(positions))
            self.cloud.points[:] = positions
            if values is not None and self.coloring.name != "none":
                self.cloud.point_data[self.coloring.name][:] = values
        if self.surface_mode and surface is not None:
            name = self.coloring.name
            if surface.n_points == 0:  # no fluid: nothing drawn, not the last frame's mesh
                self.surface_actor.visibility = False
            else:
                self.surface_actor.visibility = True
                self.mesh.copy_from(surface, deep=False)
                if name != "none":
                    if name not in self.mesh.point_data:
                        self.mesh.point_data[name] = np.zeros(self.mesh.n_points, np.float32)
                    self.mesh.set_active_scalars(name)
        if time_s is not None:
            self.time_text.input = f"t = {time_s:.3f} s"
            self._place_moving(time_s)
        self.plotter.render()  # screenshot() reads the window back, it does not render
        return np.asarray(self.plotter.screenshot(return_img=True))

    def _resize_cloud(self, count: int) -> None:
        """Give the particle cloud ``count`` points (its vertices and colour field with it)."""
        pv = pyvista()
        cloud = pv.PolyData(np.zeros((count, 3), dtype=np.float32)) if count else pv.PolyData()
        if self.coloring.name != "none":
            cloud.point_data[self.coloring.name] = np.zeros(count, dtype=np.float32)
        self.cloud.copy_from(cloud, deep=True)
        if self.coloring.name != "none":
            self.cloud.set_active_scalars(self.coloring.name)

    def close(self) -> None:
        """Release the plotter and its OpenGL context."""
        try:
            self.plotter.close()
        except Exception:  # closing must never mask the error that got us here
            pass

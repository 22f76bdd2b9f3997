"""``btfkit view``: the interactive viewer (moderngl-window).

Controls: left drag orbits the camera; right drag (or shift + left drag)
moves the selected light over the hemisphere; scroll zooms; L selects the
next light, A adds one, X removes the selected one; T / G double / halve
the tiling; E / D raise / lower the exposure by one stop; M or 1–9 switch
materials; C toggles the measured cube beside the render (with ``--cube``:
the cube's image at the measured view and light nearest to the current
ones, in the sample frame).  The frame is drawn by the mesh renderer
(:class:`.scene.MeshRenderer`) and shown through the display transform of
``btfkit render``'s PNGs (shaders/display.glsl), so a screenshot equals the
render of the same camera and lights.  The window title shows the material's model
(:meth:`Material.describe`) and frames per second.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BtfkitError
from ..geometry import spherical_to_vector

__all__ = ["ViewerParams", "run_viewer", "nearest_measured"]

log = logging.getLogger(__name__)


def nearest_measured(directions, w) -> int:
    """Index of the direction in ``directions`` (N, 3) closest in angle to ``w``."""
    d = np.asarray(directions, dtype=np.float64)
    return int(np.argmax(d @ (np.asarray(w, dtype=np.float64) / np.linalg.norm(w))))


@dataclass(frozen=True)
class ViewerParams:
    """What the window shows and how it starts (angles in degrees; see ``btfkit view --help``)."""

    fit: str | Path  # the fit folder shown first
    materials: tuple[str | Path, ...] = ()  # further fit folders (keys M, 1-9)
    cube: str | Path | None = None  # the measured cube shown beside the render (key C)
    mesh: str = "plane"  # plane, sphere, cylinder or FILE.obj
    tiles: float = 1.0  # mesh size in map tiles
    size: tuple[int, int] = (1024, 640)  # window width, height (pixels)
    view_deg: tuple[float, float] = (30.0, 0.0)  # view θ, φ
    lights_deg: tuple[tuple[float, float], ...] = ((30.0, 180.0),)  # distant lights θ, φ
    exposure: float | str = "auto"  # linear scale before display, or "auto" (tonemap.auto_exposure of the frame)
    tonemap: str = "filmic"  # filmic or none, as btfkit render's PNGs
    ambient: float = 0.0  # uniform environment radiance
    tiling: float = 1.0  # copies of the map per its physical size
    frames: int | None = None  # close after this many frames (scripts, tests)
    screenshot: str | Path | None = None  # write the last frame to this PNG

    def __post_init__(self):
        if not self.lights_deg:
            raise BtfkitError("viewer: at least one light")
        from .tonemap import TONEMAPS

        if self.tonemap not in TONEMAPS:
            raise BtfkitError(f"viewer: tone map {self.tonemap!r}, one of {', '.join(TONEMAPS)}")


def run_viewer(params: ViewerParams) -> int:
    """Open the window for ``params``; returns 0 when it closes."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY") and sys.platform.startswith("linux"):
        raise BtfkitError("btfkit view needs a display (no DISPLAY); use btfkit render, or run under xvfb-run")
    import moderngl_window as mglw

    from ..store.cube import open_cube
    from .material import cube_directions, load_material
    from .output import save_image  # noqa: F401  (import errors surface before the window opens)

    materials = [load_material(p, params.cube) for p in [params.fit, *params.materials]]
    cube = open_cube(params.cube) if params.cube else None
    viewer = type("Viewer", (_ViewerWindow, mglw.WindowConfig), {
        "gl_version": (3, 3), "title": "btfkit view", "window_size": tuple(params.size), "resizable": False,
        "vsync": False, "aspect_ratio": None, "params": params, "materials": materials, "cube": cube,
        "measured": cube_directions(cube) if cube is not None else None})
    mglw.run_window_config(viewer, args=["--window", "pyglet"])
    return 0


class _ViewerWindow:
    """The window's state and event handlers; mixed into a ``moderngl_window.WindowConfig`` by
    :func:`run_viewer`, which sets ``params``, ``materials``, ``cube`` and ``measured``."""

    params: ViewerParams
    materials: list
    cube = None
    measured = None

    def __init__(self, **kwargs):
        from .render import shader_source

        super().__init__(**kwargs)
        p = self.params
        self.view = [np.deg2rad(p.view_deg[0]), np.deg2rad(p.view_deg[1])]
        self.zoom = 1.0
        self.lights = [list(np.deg2rad(l)) for l in p.lights_deg]
        self.selected = 0
        self.tiling = p.tiling
        # "auto": metered from the linear frame (tonemap.auto_exposure, as
        # btfkit render meters its PNG) whenever what is drawn changes
        self.auto = p.exposure == "auto"
        self.exposure = 1.0 if self.auto else float(p.exposure)
        self._metered, self.shoulder = None, (0.0, 0.0)
        self.side_by_side = self.cube is not None
        self.material_index = 0
        self.frames, self.fps, self._fps_t, self._fps_n = 0, 0.0, time.perf_counter(), 0
        self.display = self.ctx.program(vertex_shader=shader_source("image.vert"),
                                        fragment_shader=shader_source("display.frag"))
        self.quad = self.ctx.vertex_array(self.display, [])
        self.cube_tex = None
        self.cube_pair = None
        self._build()

    def _build(self):
        from .mesh import mesh_by_name
        from .scene import MeshRenderer

        if getattr(self, "renderer", None):
            self.renderer.release()
        m = self.materials[self.material_index]
        mesh = mesh_by_name(self.params.mesh, m.tile_size_m, self.params.tiles)
        width, height = self.params.size
        w = width // 2 if self.side_by_side else width
        self.renderer = MeshRenderer(self.ctx, m, mesh, (w, height))

    def _light_objects(self):
        from .scene import Light

        return [Light.distant(t, p) for t, p in self.lights]

    def on_render(self, time_s, frame_time):
        import moderngl

        from .scene import orbit_camera

        r = self.renderer
        r.set_uniforms(tiling=self.tiling, exposure=1.0, ambient=self.params.ambient)
        camera = orbit_camera(r.mesh.radius, view_theta=self.view[0], view_phi=self.view[1],
                              size=r.size, fov_deg=30.0 * self.zoom)
        r.draw(camera, self._light_objects())
        scene = (tuple(self.view), self.zoom, tuple(map(tuple, self.lights)), self.tiling, self.material_index,
                 self.side_by_side, self.auto, self.exposure)
        if scene != self._metered:  # meter what is drawn, as save_png meters its image
            from .tonemap import auto_exposure, brightest, shoulder

            image = r.image()
            if self.auto:
                self.exposure = auto_exposure(image)
            self.shoulder = shoulder(self.exposure * brightest(image)) or (0.0, 0.0)
            self._metered = scene[:-1] + (self.exposure,)
        self.wnd.use()
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.ctx.clear(0.0, 0.0, 0.0)
        self.display["exposure"].value = float(self.exposure)
        self.display["tonemap"].value = 1 if self.params.tonemap == "filmic" else 0
        self.display["knee"].value, self.display["slope"].value = self.shoulder
        r.colour.use(location=0)
        self.display["image"].value = 0
        self.display["flip_y"].value = True
        right = 0.0 if self.side_by_side else 1.0
        self.display["rect"].value = (-1.0, -1.0, right, 1.0)
        self.quad.render(moderngl.TRIANGLE_STRIP, vertices=4)
        if self.side_by_side:
            self._draw_cube()
        self._count_frame()

    def _draw_cube(self):
        import moderngl

        lights, views = self.measured
        v = nearest_measured(views, spherical_to_vector(*self.view))
        li = nearest_measured(lights, spherical_to_vector(*self.lights[self.selected]))
        if self.cube_pair != (v, li):
            img = np.ascontiguousarray(np.asarray(self.cube.data[v, li]), dtype=np.float32)[..., :3]
            if self.cube_tex is not None:
                self.cube_tex.release()
            self.cube_tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes(), dtype="f4")
            self.cube_pair = (v, li)
        self.cube_tex.use(location=0)
        self.display["flip_y"].value = False
        self.display["tonemap"].value = 0  # the measured cube at the render's exposure, linear
        self.display["rect"].value = (0.0, -1.0, 1.0, 1.0)
        self.quad.render(moderngl.TRIANGLE_STRIP, vertices=4)

    def _count_frame(self):
        self.frames += 1
        self._fps_n += 1
        now = time.perf_counter()
        m = self.materials[self.material_index]
        if now - self._fps_t >= 0.5:
            self.fps = self._fps_n / (now - self._fps_t)
            self._fps_t, self._fps_n = now, 0
            self.wnd.title = (f"btfkit view — {m.name}: {m.describe()} — {self.fps:.1f} FPS — "
                              f"exposure {self.exposure:g}, tiling {self.tiling:g}")
        if self.params.frames is not None and self.frames >= self.params.frames:
            if self.params.screenshot:
                self._screenshot(self.params.screenshot)
            print(f"{m.name}: {m.describe()}; frames {self.frames}, {self.fps:.1f} FPS")
            self.wnd.close()

    def _screenshot(self, path):
        import cv2

        raw = np.frombuffer(self.wnd.fbo.read(components=3), dtype=np.uint8)
        img = raw.reshape(self.wnd.buffer_size[1], self.wnd.buffer_size[0], 3)[::-1]
        if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1])):
            raise BtfkitError(f"{path}: cannot write the screenshot")

    def on_mouse_drag_event(self, x, y, dx, dy):
        buttons = self.wnd.mouse_states
        shift = self.wnd.modifiers.shift
        if buttons.right or (buttons.left and shift):
            t, p = self.lights[self.selected]
            self.lights[self.selected] = [float(np.clip(t + dy * 0.01, 0.0, np.pi / 2 - 1e-3)), p - dx * 0.01]
        elif buttons.left:
            self.view = [float(np.clip(self.view[0] + dy * 0.01, 0.0, np.pi)), self.view[1] - dx * 0.01]

    def on_mouse_scroll_event(self, x_offset, y_offset):
        self.zoom = float(np.clip(self.zoom * 0.9 ** y_offset, 0.05, 4.0))

    def on_key_event(self, key, action, modifiers):
        keys = self.wnd.keys
        if action != keys.ACTION_PRESS:
            return
        if key == keys.L:
            self.selected = (self.selected + 1) % len(self.lights)
        elif key == keys.A and len(self.lights) < 8:
            self.lights.append([np.deg2rad(45.0), 0.0])
        elif key == keys.X and len(self.lights) > 1:
            self.lights.pop(self.selected)
            self.selected = 0
        elif key == keys.T:
            self.tiling *= 2.0
        elif key == keys.G:
            self.tiling /= 2.0
        elif key == keys.E:
            self.auto, self.exposure = False, self.exposure * 2.0
        elif key == keys.D:
            self.auto, self.exposure = False, self.exposure / 2.0
        elif key == keys.C and self.cube is not None:
            self.side_by_side = not self.side_by_side
            self._build()
        elif key == keys.M:
            self.material_index = (self.material_index + 1) % len(self.materials)
            self._build()
        else:
            for i, name in enumerate("NUMBER_1 NUMBER_2 NUMBER_3 NUMBER_4 NUMBER_5 NUMBER_6 NUMBER_7 "
                                     "NUMBER_8 NUMBER_9".split()):
                if key == getattr(keys, name) and i < len(self.materials):
                    self.material_index = i
                    self._build()

"""Meshes under several lights, drawn offscreen or into a window.

:class:`MeshRenderer` holds the GL objects of one (material, mesh) pair on a
context, so turntables, light sweeps, the benchmark and the interactive
viewer draw many frames without uploading anything again.
:func:`render_mesh` is the one-image entry point.
"""

from __future__ import annotations

from dataclasses import dataclass

import moderngl
import numpy as np

from ..errors import ConfigError, DataError
from ..geometry import PinholeCamera, spherical_to_vector
from .material import Material, bind_material, material_maps
from .mesh import Mesh
from .render import MAX_LIGHTS, _check_size, _gl, material_program, orbit_camera, world_to_clip  # noqa: F401 (orbit_camera: part of this module's API)

__all__ = ["Light", "orbit_camera", "turntable", "MeshRenderer", "render_mesh"]


@dataclass
class Light:
    """A distant light (``point`` False: ``vector`` is the unit direction
    towards it, ``power`` its irradiance at normal incidence) or a point
    light (``vector`` its position in metres, ``power`` its intensity I:
    irradiance I/d²), RGB."""

    vector: tuple[float, float, float]
    power: tuple[float, float, float] = (1.0, 1.0, 1.0)
    point: bool = False

    @classmethod
    def distant(cls, theta: float, phi: float, irradiance=1.0) -> "Light":
        return cls(tuple(spherical_to_vector(theta, phi)), _rgb(irradiance), False)

    @classmethod
    def at(cls, position, intensity=1.0) -> "Light":
        return cls(tuple(float(x) for x in position), _rgb(intensity), True)


def _rgb(x) -> tuple[float, float, float]:
    a = np.broadcast_to(np.asarray(x, dtype=np.float64), (3,))
    if not np.isfinite(a).all() or (a < 0).any():
        raise ConfigError(f"light power {x!r}: must be finite and ≥ 0")
    return tuple(float(v) for v in a)


def turntable(angle: float) -> np.ndarray:
    """4×4 rotation by ``angle`` (rad) about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


class MeshRenderer:
    """GL state for drawing ``material`` on ``mesh`` into W × H float32 images.

    ``shader`` "mesh" (the material) or "plain" (the benchmark's baseline:
    the diffuse map with a Lambert term).  Use as a context manager or call
    :meth:`release`.
    """

    def __init__(self, ctx: moderngl.Context, material: Material, mesh: Mesh, size=(512, 512), *,
                 shader: str = "mesh", linear_filter: bool = True, samples: int = 0):
        self.ctx, self.material, self.mesh = ctx, material, mesh
        self.size = tuple(int(s) for s in size)
        self._objects: list = []
        _check_size(ctx, *self.size, "image")
        maps = material_maps(material)
        rows, cols = maps["rho_d"].shape[:2]
        _check_size(ctx, cols, rows, "parameter maps")
        self.prog = material_program(ctx, shader, maps, vertex="mesh")
        self._objects.append(self.prog)
        bind_material(ctx, self.prog, maps, self._objects, linear=linear_filter, repeat=True,
                      cos_included=material.cos_included)
        # bind_material put texture i on unit i; draw() binds them again, since
        # whoever shares the context (a window's display pass) may have used
        # those units in between
        self.textures = [o for o in self._objects if isinstance(o, (moderngl.Texture, moderngl.TextureArray))]
        self.vbo = ctx.buffer(mesh.vertex_data().tobytes())
        self._objects.append(self.vbo)
        names = ("position", "normal", "tangent", "uv_m")
        # attributes the compiler dropped (the plain shader has no tangent) are skipped
        content = [(self.vbo, _layout(self.prog, names), *[n for n in names if n in self.prog])]
        self.vao = ctx.vertex_array(self.prog, content)
        self._objects.append(self.vao)
        self.colour = ctx.texture(self.size, 4, dtype="f4")
        self.depth = ctx.depth_renderbuffer(self.size)
        self.fbo = ctx.framebuffer(color_attachments=[self.colour], depth_attachment=self.depth)
        self._objects += [self.colour, self.depth, self.fbo]
        self.set_uniforms()

    def set_uniforms(self, *, tiling: float = 1.0, exposure: float = 1.0, ambient=0.0) -> None:
        tile = self.material.tile_size_m
        for name, value in (("tile_size_m", tile), ("tiling", float(tiling)), ("exposure", float(exposure)),
                            ("ambient", _rgb(ambient))):
            if name in self.prog:
                self.prog[name].value = value
        if not tiling > 0:
            raise ConfigError(f"tiling: {tiling!r}, must be positive")

    def draw(self, camera: PinholeCamera, lights, *, model=None, target=None) -> None:
        """Draw into ``target`` (a framebuffer; the renderer's own by default)."""
        lights = list(lights)
        if len(lights) > MAX_LIGHTS:
            raise ConfigError(f"{len(lights)} lights, at most {MAX_LIGHTS}")
        model = np.eye(4) if model is None else np.asarray(model, dtype=np.float64)
        eye = camera.centre
        centre_dist = float(np.linalg.norm(eye))
        reach = self.mesh.radius
        near = max(centre_dist - reach, 1e-3 * centre_dist) * 0.5
        far = 2.0 * (centre_dist + reach)
        pos = np.zeros((MAX_LIGHTS, 4), np.float32)
        power = np.zeros((MAX_LIGHTS, 3), np.float32)
        for i, light in enumerate(lights):
            pos[i, :3], pos[i, 3] = light.vector, 1.0 if light.point else 0.0
            power[i] = light.power
        values = {"world_to_clip": world_to_clip(camera, near, far).T.astype("f4").tobytes(),
                  "model": model.T.astype("f4").tobytes(), "light_position": pos.tobytes(),
                  "light_power": power.tobytes()}
        for name, data in values.items():
            self.prog[name].write(data)
        for name, value in (("eye", tuple(float(v) for v in eye)), ("n_lights", len(lights))):
            if name in self.prog:  # the plain shader has no use for the eye
                self.prog[name].value = value
        for unit, tex in enumerate(self.textures):
            tex.use(location=unit)
        fbo = target or self.fbo
        fbo.use()
        self.ctx.viewport = (0, 0, *self.size) if target is None else target.viewport
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.ctx.disable(moderngl.BLEND)
        self.ctx.front_face = "ccw"
        if target is None:
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.vao.render(moderngl.TRIANGLES)

    def image(self) -> np.ndarray:
        """The last frame as (H, W, 3) float32, row 0 at the top."""
        data = np.frombuffer(self.fbo.read(components=4, dtype="f4"), dtype=np.float32)
        return np.ascontiguousarray(data.reshape(self.size[1], self.size[0], 4)[::-1, :, :3])

    def render(self, camera, lights, *, model=None) -> np.ndarray:
        self.draw(camera, lights, model=model)
        return self.image()

    def release(self) -> None:
        for obj in reversed(self._objects):
            obj.release()
        self._objects = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _layout(prog, names) -> str:
    """Vertex layout of ``Mesh.vertex_data`` with dropped attributes padded."""
    sizes = dict(zip(("position", "normal", "tangent", "uv_m"), (3, 3, 4, 2)))
    return " ".join(f"{sizes[n]}f" if n in prog else f"{sizes[n] * 4}x" for n in names)


def render_mesh(material: Material, mesh: Mesh, lights, *, view_theta: float, view_phi: float, size=(512, 512),
                exposure: float = 1.0, ambient=0.0, tiling: float = 1.0, fov_deg: float = 30.0, distance=None,
                model=None, linear_filter: bool = True, shader: str = "mesh", ctx=None) -> np.ndarray:
    """Linear image (H, W, 3) float32: ``mesh`` seen by :func:`orbit_camera`
    under ``lights`` (a list of :class:`Light`) and a uniform environment of
    radiance ``ambient``; each pixel is exposure · (Σ_l E_l·value_l + π ρ_d
    L_a), value_l the material's cube value with cos θ_i applied once (see
    shaders/material.glsl).  Background black; row 0 at the top."""
    if not lights and not np.any(np.asarray(ambient)):
        raise DataError("render_mesh: no lights and no ambient term: the image would be black")
    camera = orbit_camera(mesh.radius, view_theta=view_theta, view_phi=view_phi, size=size, distance=distance,
                          fov_deg=fov_deg)
    with _gl(ctx) as (ctx, _objects):
        with MeshRenderer(ctx, material, mesh, size, shader=shader, linear_filter=linear_filter) as r:
            r.set_uniforms(tiling=tiling, exposure=exposure, ambient=ambient)
            return r.render(camera, lights, model=model)

"""Offscreen OpenGL rendering of fitted Lafortune parameter maps.

The shaders in ``shaders/`` evaluate the model of
:mod:`btfkit.reflectance.lafortune` per fragment; the model's constants reach
them as ``#define`` lines from :func:`btfkit.reflectance.constants.glsl_defines`
inserted after the ``#version`` line, so the GPU and the CPU clamp alike.
Parameters travel to the GPU as float16 textures: ρ_d and ρ_s as RGBA 2D
textures, the lobes as a 2D array texture with one layer per lobe holding
(C_x, C_y, C_z, n).

Two entry points:

* :func:`evaluate_texels_gl` — one fragment per texel with per-texel
  directions, the hook that checks the shaders against the CPU model;
* :func:`render_plane` — the sample as a textured plane seen by a perspective
  camera under one distant light, the preview (the mesh renderer's code
  path, :mod:`.scene`).
"""

from __future__ import annotations

import contextlib
import re
from importlib import resources
from pathlib import Path

import cv2
import moderngl
import numpy as np

from ..errors import DataError, ConfigError
from ..geometry import PinholeCamera, look_at, spherical_to_vector
from ..reflectance import LafortuneParams, MAX_LOBES
from ..reflectance import constants
from .gl import create_context
from .residual import MAX_RESIDUAL_RANK, MAX_TABLE_DIRECTIONS, WALK_STEPS, WALK_TOLERANCE

__all__ = [
    "shader_source",
    "material_program",
    "parameter_maps",
    "evaluate_texels_gl",
    "plane_camera",
    "world_to_clip",
    "render_plane",
    "save_png",
]

_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"([^"]+)"[ \t]*$', re.MULTILINE)


#: Most lights the mesh shaders sum.
MAX_LIGHTS = 8


def viewer_defines(groups: int | None = None, clustered: bool = True, guided: bool = False,
                   lobes: int | None = None, blend: bool = True, end_tested_loops: bool = True) -> str:
    """``#define`` lines of the viewer's own limits (after the model's).

    ``groups`` RGBA groups of basis functions (⌈K/4⌉) and ``clustered``
    (several bases and a cluster map) size the program's basis code: by
    default the most the viewer draws, MAX_RESIDUAL_RANK and clusters;
    :func:`material_program` compiles just what its material needs, since
    llvmpipe's compile time grows with the unrolled basis loops.
    ``guided`` compiles in the lobe-guided interpolation of a ``guided``
    fit (the lobes at the 9 table pairs, ``VIEWER_GUIDED``).  ``lobes``
    (default MAX_LOBES) is the material's lobe count and ``blend`` whether
    its lobe_blend map marks any footprint (``VIEWER_BLEND``): llvmpipe
    executes both sides of a branch, so code a material cannot reach is
    left out of its program rather than branched around.

    ``end_tested_loops`` (``VIEWER_END_TESTED_LOOPS``): the loops over the
    lights and over a blended footprint's taps test at their end.  llvmpipe
    runs a loop's first pass, and every later pass it starts, in full for a
    group of fragments (masked, never branched around), so a test at the
    start costs a pass past the last light, and the taps a masked pass
    everywhere; SwiftShader (the browser's software WebGL) is faster with
    the tests at the start, so the exported page compiles them so (the two
    forms give the same values, bit for bit).
    """
    g = MAX_RESIDUAL_RANK // 4 if groups is None else int(groups)
    if not 0 <= g <= MAX_RESIDUAL_RANK // 4:
        raise DataError(f"basis groups {g}: outside 0..{MAX_RESIDUAL_RANK // 4}")
    k = MAX_LOBES if lobes is None else int(lobes)
    if not 0 <= k <= MAX_LOBES:
        raise DataError(f"lobes {k}: outside 0..{MAX_LOBES}")
    return "\n".join([
        f"#define VIEWER_MAX_LIGHTS {MAX_LIGHTS}",
        f"#define VIEWER_MAX_RESIDUAL_GROUPS {g}",
        f"#define VIEWER_RESIDUAL_LAYERS {3 * g}",  # R, G and B coefficients per group
        f"#define VIEWER_MAX_RESIDUAL_LAYERS {max(3 * g, 1)}",  # a GLSL array needs an element
        f"#define VIEWER_CLUSTERED {int(bool(clustered))}",
        f"#define VIEWER_GUIDED {int(bool(guided))}",
        f"#define VIEWER_LOBES {k}",
        f"#define VIEWER_LOBE_ARRAY {max(k, 1)}",  # a GLSL array needs an element
        f"#define VIEWER_BLEND {int(bool(blend) and k > 0)}",
        f"#define VIEWER_WALK_STEPS {WALK_STEPS}",
        f"#define VIEWER_TABLE_DIRECTIONS {MAX_TABLE_DIRECTIONS}",
        f"#define VIEWER_WALK_TOLERANCE {WALK_TOLERANCE:.9e}",
        f"#define VIEWER_INV_SQRT2 {1 / np.sqrt(2.0):.9e}",
        f"#define VIEWER_PI {np.pi:.9e}",
        "#define VIEWER_TAPS 4",  # texels of a linear filter's footprint
        "#define VIEWER_TEXEL_CENTRE 0.5",  # texel i covers [i, i + 1): its centre is i + ½
        f"#define VIEWER_END_TESTED_LOOPS {int(bool(end_tested_loops))}",
    ])


def shader_source(name: str, *, groups: int | None = None, clustered: bool = True, guided: bool = False,
                  lobes: int | None = None, blend: bool = True, end_tested_loops: bool = True) -> str:
    """The GLSL text of shader ``name`` as compiled: ``#include "file"`` lines
    replaced (recursively, each file once) by that file from ``shaders/``,
    and the model's ``#define`` lines, then the viewer's
    (:func:`viewer_defines` of ``groups``, ``clustered``, ``guided``),
    inserted right after the ``#version`` line (GLSL requires ``#version``
    first); ``lobes``, ``blend`` and ``end_tested_loops`` as :func:`viewer_defines`."""
    folder = resources.files(__package__) / "shaders"
    seen: set[str] = set()

    def expand(match):
        file = match.group(1)
        if file in seen:
            return ""
        seen.add(file)
        return _INCLUDE.sub(expand, (folder / file).read_text(encoding="utf-8"))

    text = _INCLUDE.sub(expand, (folder / name).read_text(encoding="utf-8"))
    first, _, rest = text.partition("\n")
    if not first.startswith("#version"):
        raise DataError(f"shader {name}: first line must be #version, got {first!r}")
    defines = viewer_defines(groups, clustered, guided, lobes, blend, end_tested_loops)
    return f"{first}\n{constants.glsl_defines()}\n{defines}\n{rest}"


def program_options(maps: dict) -> dict:
    """The :func:`shader_source` options of the material of ``maps``: its
    basis groups, clusters, guidance, lobe count and whether any footprint
    blends lobe values."""
    return dict(groups=int(maps["groups"]), clustered=int(maps.get("clusters", 1)) > 1,
                guided=bool(maps.get("guided", False)), lobes=int(maps["n_lobes"]),
                blend=bool(np.any(maps["lobe_blend"])) if "lobe_blend" in maps else True)


def _program(ctx: moderngl.Context, stem: str, vertex: str | None = None, **options) -> moderngl.Program:
    return ctx.program(
        vertex_shader=shader_source(f"{vertex or stem}.vert", **options),
        fragment_shader=shader_source(f"{stem}.frag", **options),
    )


def material_program(ctx: moderngl.Context, stem: str, maps: dict, vertex: str | None = None) -> moderngl.Program:
    """Program ``stem`` compiled for the material of ``maps``
    (:func:`btfkit.viewer.material.material_maps`): as many basis groups as
    it has, the cluster code only when it is clustered, the lobe-guided
    interpolation only for a guided material, its own number of lobes and
    the value blending of lobes only where its lobe_blend map marks a
    footprint (:func:`program_options`)."""
    return _program(ctx, stem, vertex, **program_options(maps))


@contextlib.contextmanager
def _gl(ctx):
    """Make ``ctx`` (or a fresh context, released afterwards) current and
    release every GL object registered on the yielded list on exit."""
    own = ctx is None
    ctx = create_context() if own else ctx
    objects: list = []
    try:
        with ctx:
            try:
                yield ctx, objects
            finally:
                for obj in reversed(objects):
                    obj.release()
    finally:
        if own:
            ctx.release()


def _rgb_map(name: str, values, rows: int, cols: int) -> np.ndarray:
    """(rows, cols, 1 or 3) → (rows, cols, 4) float16 RGBA, alpha 0."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape not in ((rows, cols, 1), (rows, cols, 3)):
        raise DataError(f"{name}: shape {a.shape}, expected ({rows}, {cols}, 1 or 3)")
    out = np.zeros((rows, cols, 4), dtype=np.float16)
    with np.errstate(over="ignore"):  # overflow to inf is reported by _check_float16
        out[..., :3] = a  # one channel broadcasts to grey
    return out


def _check_float16(name: str, a16: np.ndarray, a) -> None:
    bad = ~np.isfinite(a16)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(
            f"{name}[{', '.join(map(str, idx))}] = {np.asarray(a)[idx]!r} "
            "is not finite in float16 (|x| ≤ 65504)"
        )


def parameter_maps(params: LafortuneParams) -> dict[str, np.ndarray]:
    """The float16 arrays uploaded as textures, validated.

    ``rho_d``/``rho_s``: (rows, cols, 4) RGBA; ``lobes``: (layers, rows, cols,
    4) with layer j = (C_x, C_y, C_z, n) of lobe j (one zero layer when K = 0,
    since an array texture needs a layer); ``n_lobes``: K as a 0-d array.
    """
    rho_d = np.asarray(params.rho_d)
    if rho_d.ndim != 3:
        raise DataError(f"rho_d: shape {rho_d.shape}, expected (rows, cols, channels)")
    rows, cols = rho_d.shape[:2]
    k = params.n_lobes
    if k > MAX_LOBES:
        raise DataError(f"lobe_n: {k} lobes, at most {MAX_LOBES}")
    lobe_c = np.asarray(params.lobe_c, dtype=np.float64)
    lobe_n = np.asarray(params.lobe_n, dtype=np.float64)
    if lobe_c.shape != (rows, cols, k, 3) or lobe_n.shape != (rows, cols, k):
        raise DataError(
            f"lobe_c {lobe_c.shape} / lobe_n {lobe_n.shape}: "
            f"expected ({rows}, {cols}, {k}, 3) / ({rows}, {cols}, {k})"
        )
    maps = {"rho_d": _rgb_map("rho_d", params.rho_d, rows, cols),
            "rho_s": _rgb_map("rho_s", params.rho_s, rows, cols)}
    lobes = np.zeros((max(k, 1), rows, cols, 4), dtype=np.float16)
    with np.errstate(over="ignore"):
        lobes[:k, ..., :3] = np.moveaxis(lobe_c, 2, 0)
        lobes[:k, ..., 3] = np.moveaxis(lobe_n, 2, 0)
    maps["lobes"] = lobes
    maps["lobe_blend"] = lobe_blend_map(maps["rho_d"][..., :3], maps["rho_s"][..., :3], lobes[:k])
    _check_float16("rho_d", maps["rho_d"][..., :3], np.broadcast_to(params.rho_d, (rows, cols, 3)))
    _check_float16("rho_s", maps["rho_s"][..., :3], np.broadcast_to(params.rho_s, (rows, cols, 3)))
    _check_float16("lobe_c", np.moveaxis(lobes[:k, ..., :3], 0, 2), lobe_c)
    _check_float16("lobe_n", np.moveaxis(lobes[:k, ..., 3], 0, 2), lobe_n)
    maps["n_lobes"] = np.asarray(k)
    return maps


#: Blend the footprint's values where parameter interpolation could be off by
#: more than this, relative to the lobe (2⁻⁸: below an 8-bit code's step)
BLEND_TOLERANCE = 2.0**-8


def lobe_blend_map(rho_d, rho_s, lobes) -> np.ndarray:
    """(rows, cols) float16, 1 where a bilinear footprint whose first tap is
    texel (r, c) — taps (r, c), (r, c+1), (r+1, c), (r+1, c+1), wrapping —
    must blend the taps' lobe *values* instead of interpolating their
    parameters; 0 where interpolating C and n is as good.

    ρ_d and ρ_s enter the value linearly, so filtering them is filtering the
    value; a lobe max(0, b)^n = e^g, g = n ln b, b = C·(ω_r ⊙ ω_i), does not.
    With weights w_a summing to 1, Σ w_a e^{g_a} − e^{Σ w_a g_a} ≈
    e^ḡ · ½ Σ w_a (g_a − ḡ)², so the relative error of parameter
    interpolation is at most ½·Δg², Δg = max_a |g_a − ḡ|.  Where the lobe is
    at least 2⁻⁸ of its peak, |ln b| ≤ 8 ln 2 / n̄, and near its axis
    |ln b_a − ln b̄| ≤ ‖C_a − C̄‖ / ‖C̄‖, so
    Δg ≤ 8 ln 2 · max_a |n_a − n̄| / n̄ + n̄ · max_a ‖C_a − C̄‖ / ‖C̄‖;
    interpolating ρ_s with the lobe adds the covariance term
    max_a |ρ_s,a − ρ̄_s| / ρ̄_s · Δg.  Relative to the whole value the error
    is that times the lobe's share of it, at most σ = ρ̄_s P / (ρ̄_d + ρ̄_s P)
    with P = max(1, max_k |C̄_k|)^n̄ the lobe's largest value (|ω_r ⊙ ω_i|
    sums to ≤ 1), the largest over the channels.  A block is blended when
    either term times σ exceeds :data:`BLEND_TOLERANCE` (any lobe), or when
    C̄ = 0 while a tap's C is not (a lobe on one side only).  Exponents are
    clamped as the shader clamps them.  ``rho_d``, ``rho_s`` (rows, cols, 3)
    and ``lobes`` (K, rows, cols, 4) as :func:`parameter_maps` lays them out
    (C_x, C_y, C_z, n).
    """
    lobes = np.asarray(lobes, dtype=np.float64)
    rho = np.asarray(rho_s, dtype=np.float64)
    k, rows, cols = lobes.shape[:3]
    blend = np.zeros((rows, cols), dtype=bool)
    if k == 0:
        return blend.astype(np.float16)
    shifts = ((0, 0), (0, 1), (1, 0), (1, 1))
    taps = np.stack([np.roll(lobes, (-dr, -dc), axis=(1, 2)) for dr, dc in shifts])
    rho_taps = np.stack([np.roll(rho, (-dr, -dc), axis=(0, 1)) for dr, dc in shifts])
    rho_mean = rho_taps.mean(axis=0)
    diffuse = np.stack([np.roll(np.asarray(rho_d, np.float64), (-dr, -dc), axis=(0, 1)) for dr, dc in shifts]).mean(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho_spread = np.where(rho_mean > 0, np.abs(rho_taps - rho_mean).max(axis=0) / rho_mean, 0.0).max(axis=-1)
    c, n = taps[..., :3], np.clip(taps[..., 3], constants.EXPONENT_MIN, constants.EXPONENT_MAX)
    c_mean, n_mean = c.mean(axis=0), n.mean(axis=0)
    c_norm = np.linalg.norm(c_mean, axis=-1)
    c_spread = np.linalg.norm(c - c_mean, axis=-1).max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dg = 8 * np.log(2) * np.abs(n - n_mean).max(axis=0) / n_mean + n_mean * c_spread / c_norm
    dg = np.where(c_norm > 0, dg, np.where(c_spread > 0, np.inf, 0.0))  # C̄ = 0: equal (no lobe) or one-sided
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        peak = np.maximum(1.0, np.abs(c_mean).max(axis=-1)) ** n_mean  # (K, rows, cols)
        lobe = rho_mean[None] * peak[..., None]
        share = np.nan_to_num(lobe / (diffuse[None] + lobe), nan=1.0).max(axis=-1)  # ∞/∞: the lobe is all
    share = np.where(rho_mean.max(-1)[None] > 0, share, 0.0)
    error = np.maximum(0.5 * dg**2, rho_spread * dg)
    blend = (np.nan_to_num(error * share, nan=np.inf) > BLEND_TOLERANCE).any(axis=0)
    return blend.astype(np.float16)


def _direction_map(name: str, w, rows: int, cols: int) -> np.ndarray:
    a = np.asarray(w, dtype=np.float32)
    if a.shape != (rows, cols, 3):
        raise DataError(f"{name}: shape {a.shape}, expected ({rows}, {cols}, 3)")
    if not np.isfinite(a).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise DataError(f"{name}[{', '.join(map(str, idx))}] is not finite")
    out = np.zeros((rows, cols, 4), dtype=np.float32)
    out[..., :3] = a
    return out


def _check_size(ctx, cols: int, rows: int, what: str) -> None:
    limit = int(ctx.info["GL_MAX_TEXTURE_SIZE"])
    if not (0 < cols <= limit and 0 < rows <= limit):
        raise DataError(f"{what}: {cols} × {rows} outside 1..{limit} (GL_MAX_TEXTURE_SIZE)")


def evaluate_texels_gl(params: LafortuneParams, wi, wr, cos_included: bool = True, *, residual=None,
                       uv=None, linear: bool = True, repeat: bool = False, ctx=None) -> np.ndarray:
    """Cube values (rows, cols, 3) float32 computed by the shaders.

    One fragment per texel of a cols × rows float32 framebuffer evaluates
    :func:`btfkit.reflectance.btf_value` for the texel's float16 parameters
    and its own directions ``wi``/``wr`` (rows, cols, 3), read as float32,
    plus, with a :class:`~btfkit.viewer.material.Residual`, the basis term
    s·H of :func:`btfkit.viewer.residual.residual_value` (where ω_i,z > 0
    when ``cos_included``; float16 s, float32 H, the texel's cluster), less
    :func:`btfkit.viewer.residual.guide_table_value` for a guided one.

    With ``uv`` (rows, cols, 2) fragment (row, col) reads the material at
    texture coordinate uv[row, col] instead, through the material's
    filtering (``linear``, ``repeat``) as a mesh does — for clustered
    materials the value-blending footprint of shaders/material.glsl.
    ``ctx``: a moderngl context to use; a fresh one by default.
    """
    from .material import Material, bind_material, material_maps

    maps = material_maps(Material(params, 1.0, cos_included, residual))
    rows, cols = maps["rho_d"].shape[:2]
    wi_map = _direction_map("wi", wi, rows, cols) if uv is None else None
    wr_map = _direction_map("wr", wr, rows, cols) if uv is None else None
    size = (cols, rows)
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float32)
        if uv.ndim != 3 or uv.shape[2] != 2 or not np.isfinite(uv).all():
            raise DataError(f"uv: shape {uv.shape}, expected finite (rows, cols, 2)")
        size = (uv.shape[1], uv.shape[0])
        wi_map = _direction_map("wi", wi, uv.shape[0], uv.shape[1])
        wr_map = _direction_map("wr", wr, uv.shape[0], uv.shape[1])
    with _gl(ctx) as (ctx, objects):
        _check_size(ctx, cols, rows, "parameter maps")
        _check_size(ctx, *size, "texel framebuffer")
        prog = material_program(ctx, "texels", maps)
        objects.append(prog)
        unit = bind_material(ctx, prog, maps, objects, linear=uv is not None and linear,
                             repeat=uv is not None and repeat, cos_included=cos_included)
        uv_map = np.zeros((size[1], size[0], 4), np.float32)
        if uv is not None:
            uv_map[..., :2] = uv
        for unit, (name, data) in enumerate((("wi_map", wi_map), ("wr_map", wr_map), ("uv_map", uv_map)),
                                            start=unit):
            tex = ctx.texture(size, 4, data.tobytes(), dtype="f4")
            objects.append(tex)
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            tex.use(location=unit)
            if name in prog:  # a material without lobes or basis does not look at ω_r
                prog[name].value = unit
        if "at_uv" in prog:
            prog["at_uv"].value = uv is not None
        out = _draw(ctx, objects, prog, size, [], moderngl.TRIANGLE_STRIP, vertices=4)
    return out  # framebuffer row y is texel row y: no flip


def _draw(ctx, objects, prog, size, content, mode, vertices=-1) -> np.ndarray:
    """Render into a cleared float32 framebuffer of ``size`` = (W, H) and read
    it back as (H, W, 3), bottom row first (GL window coordinates)."""
    target = ctx.texture(size, 4, dtype="f4")
    fbo = ctx.framebuffer(color_attachments=[target])
    vao = ctx.vertex_array(prog, content)
    objects.extend([target, fbo, vao])
    fbo.use()
    ctx.viewport = (0, 0, *size)
    ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
    fbo.clear(0.0, 0.0, 0.0, 0.0)
    vao.render(mode, vertices=vertices)
    data = np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32)
    return data.reshape(size[1], size[0], 4)[..., :3].copy()


def plane_camera(rows: int, cols: int, pitch_m: float, *, view_theta: float, view_phi: float,
                 size=(512, 512), distance=None, fov_deg: float = 30.0, tiles: int = 1) -> PinholeCamera:
    """The distortion-free camera :func:`render_plane` sees the sample with.

    It sits at ``distance`` (metres) from the sample centre in direction
    (θ_v, φ_v) and looks at the centre; ``fov_deg`` is the vertical field of
    view; the principal point is the image centre, ((W−1)/2, (H−1)/2), since
    pixel centres are integers.  By default the distance makes the sphere
    around the (tiled) plane just fill the narrower field of view:
    d = R / sin(fov/2).  Image "up" is −∂ω/∂θ, the direction towards the
    zenith, which stays defined at θ_v = 0 (it then points away from φ_v).
    """
    if not (0.0 <= view_theta < np.pi / 2):
        raise ConfigError(f"view_theta: {view_theta!r} rad, must lie in [0, π/2) (above the sample)")
    radius = 0.5 * np.hypot(rows, cols) * pitch_m * tiles
    return orbit_camera(radius, view_theta=view_theta, view_phi=view_phi, size=size, distance=distance,
                        fov_deg=fov_deg, name="plane-view")


def orbit_camera(radius: float, *, view_theta: float, view_phi: float, size=(512, 512), distance=None,
                 fov_deg: float = 30.0, name: str = "orbit") -> PinholeCamera:
    """A camera in direction (θ_v, φ_v) from the origin looking at it, far
    enough (d = radius / sin(fov/2) on the narrower axis) for a sphere of
    ``radius`` to fill the view; ``fov_deg`` is the vertical field of view,
    the principal point the image centre; image up is −∂ω/∂θ (towards the
    zenith), θ_v ∈ [0, π]."""
    width, height = (int(s) for s in size)
    if not (0.0 <= view_theta <= np.pi):
        raise ConfigError(f"view_theta: {view_theta!r} rad, must lie in [0, π]")
    if not (0.0 < fov_deg < 180.0):
        raise ConfigError(f"fov_deg: {fov_deg!r}, must lie in (0, 180)")
    if width < 1 or height < 1:
        raise ConfigError(f"size: {size!r}, must be positive")
    half_v = np.deg2rad(fov_deg) / 2.0
    half_h = np.arctan(np.tan(half_v) * width / height)
    if distance is None:
        distance = radius / np.sin(min(half_v, half_h))
    if not distance > 0:
        raise ConfigError(f"distance: {distance!r} m, must be positive")
    view = spherical_to_vector(view_theta, view_phi)
    up = -np.array([np.cos(view_theta) * np.cos(view_phi), np.cos(view_theta) * np.sin(view_phi),
                    -np.sin(view_theta)])
    R, t = look_at(distance * view, np.zeros(3), up)
    f = (height / 2.0) / np.tan(half_v)
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return PinholeCamera(K, np.zeros(5), R, t, width, height, name=name)


def world_to_clip(camera: PinholeCamera, near: float, far: float) -> np.ndarray:
    """4×4 matrix from sample-frame points to GL clip coordinates whose
    window position equals ``camera.project`` (OpenCV pixel (u, v), v down)
    at window (u + ½, H − v − ½); depth maps [near, far] to [−1, 1]."""
    W, H = camera.width, camera.height
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    proj = np.array([
        [2 * fx / W, 0.0, 2 * (cx + 0.5) / W - 1, 0.0],
        [0.0, -2 * fy / H, 1 - 2 * (cy + 0.5) / H, 0.0],
        [0.0, 0.0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, 1.0, 0.0],
    ])
    extrinsic = np.eye(4)
    extrinsic[:3, :3], extrinsic[:3, 3] = camera.R, camera.t
    return proj @ extrinsic


def render_plane(params: LafortuneParams, pitch_m: float, *, view_theta: float, view_phi: float,
                 light_theta: float, light_phi: float, size=(512, 512), exposure: float = 1.0,
                 distance=None, fov_deg: float = 30.0, light_irradiance=1.0, tiles: int = 1,
                 linear_filter: bool = True, ctx=None) -> np.ndarray:
    """Linear image (H, W, 3) float32 of the sample lit by a distant light.

    The sample is the plane z = 0 of the sample frame, ``tiles`` × ``tiles``
    copies of the rows × cols texel map of pitch ``pitch_m`` centred on the
    origin (x along columns, y along rows, DESIGN.md), seen by
    :func:`plane_camera`.  Each pixel is
    exposure · E · f_r(ω_i, ω_r) · max(0, cos θ_i) with ω_i the light
    direction (θ_l, φ_l), ω_r the unit vector from the surface point to the
    eye and E = ``light_irradiance`` (scalar or RGB) the irradiance at normal
    incidence; the background is black.  Row 0 of the image is its top.
    ``linear_filter`` interpolates the parameters between texels (a
    preview); False shows each texel's own parameters.  Drawn by the mesh
    renderer (:class:`.scene.MeshRenderer`) on :func:`.mesh.plane_mesh`, the
    code path of ``btfkit render`` and ``btfkit view``.
    """
    from .material import Material
    from .mesh import plane_mesh
    from .scene import Light, MeshRenderer

    if int(tiles) < 1:
        raise ConfigError(f"tiles: {tiles!r}, must be ≥ 1")
    tiles = int(tiles)
    rows, cols = parameter_maps(params)["rho_d"].shape[:2]
    camera = plane_camera(rows, cols, pitch_m, view_theta=view_theta, view_phi=view_phi, size=size,
                          distance=distance, fov_deg=fov_deg, tiles=tiles)
    light = Light(tuple(float(v) for v in spherical_to_vector(light_theta, light_phi)),
                  tuple(float(v) for v in np.broadcast_to(np.asarray(light_irradiance, np.float64), (3,))))
    mesh = plane_mesh(cols * pitch_m * tiles, rows * pitch_m * tiles)
    with _gl(ctx) as (ctx, _objects):
        with MeshRenderer(ctx, Material(params, pitch_m, True), mesh, (camera.width, camera.height),
                          linear_filter=linear_filter) as r:
            image = r.render(camera, [light])
    return image * np.float32(exposure)


def save_png(path, linear_rgb, exposure: float | str = 1.0, tonemap: str = "none", white: float | None = None) -> None:
    """Write linear RGB (H, W, 3) as an 8-bit sRGB PNG, atomically.

    Values are scaled by ``exposure`` (a number, or "auto":
    :func:`.tonemap.auto_exposure`), tone mapped and sRGB-encoded
    (:func:`.tonemap.display_encode`: ``tonemap`` "filmic", its shoulder
    keeping ``white`` — by default the image's brightest exposed channel —
    below code 255; "none": linear, clipped to [0, 1]) and rounded to 8
    bits; +inf saturates to white.  The
    file is written to a temporary name beside ``path``, fsynced and
    renamed, so an existing file is never left half-written.
    """
    from .tonemap import display_encode, resolve_exposure

    path = Path(path)
    rgb = np.asarray(linear_rgb, dtype=np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise DataError(f"{path}: image shape {rgb.shape}, expected (H, W, 3)")
    if np.isnan(rgb).any():
        idx = tuple(int(i) for i in np.argwhere(np.isnan(rgb))[0])
        raise DataError(f"{path}: image pixel {idx[:2]} channel {idx[2]} is NaN")
    encoded = np.clip(display_encode(rgb * resolve_exposure(exposure, rgb), tonemap, white), 0.0, 1.0)
    codes = np.rint(encoded * 255.0).astype(np.uint8)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(codes[..., ::-1]))  # OpenCV wants BGR
    if not ok:
        raise DataError(f"{path}: PNG encoding failed")
    from ..store.atomic import atomic_write_bytes

    atomic_write_bytes(path, png.tobytes())  # temporary name, fsync, rename; the mode open() would give

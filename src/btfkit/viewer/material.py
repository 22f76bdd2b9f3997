"""A fitted material as the viewer draws it: parameter maps, residual, scale.

:func:`material_maps` turns a :class:`Material` into the arrays uploaded as
textures (float16 parameter maps, float32 direction tables) and
:func:`bind_material` uploads them and points every sampler of a program
built on ``shaders/material.glsl`` at its own texture unit (GL forbids two
sampler types on one unit, so unused samplers get 1 × 1 placeholders).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import moderngl
import numpy as np

from ..errors import DataError
from ..reflectance import LafortuneParams
from .residual import MAX_RESIDUAL_RANK, DirectionLookup, build_lookup

__all__ = ["Residual", "Material", "cube_directions", "load_material", "material_maps", "bind_material"]

log = logging.getLogger(__name__)


@dataclass
class Residual:
    """s (rows, cols, C, k) per-texel weights, h (k, V, L) the shared basis,
    and the triangulated light and view direction tables it is indexed by."""

    s: np.ndarray
    h: np.ndarray
    lights: DirectionLookup
    views: DirectionLookup

    @property
    def rank(self) -> int:
        return int(self.h.shape[0])


@dataclass
class Material:
    """params (rows, cols); pitch_m the texel pitch; cos_included as the
    fitted cube; residual or None; name for display."""

    params: LafortuneParams
    pitch_m: float
    cos_included: bool = True
    residual: Residual | None = None
    name: str = "material"

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(np.shape(self.params.rho_d)[:2])

    @property
    def tile_size_m(self) -> tuple[float, float]:
        """(width, height) of one copy of the map: cols·pitch, rows·pitch."""
        rows, cols = self.shape
        return cols * self.pitch_m, rows * self.pitch_m


def cube_directions(cube) -> tuple[np.ndarray, np.ndarray]:
    """(lights (L, 3), views (V, 3)): each cube direction seen from the
    sample as a whole, the normalised mean of its per-texel directions."""
    def mean(d):
        m = np.asarray(d, dtype=np.float64).reshape(d.shape[0], -1, 3).mean(axis=1)
        return m / np.linalg.norm(m, axis=1, keepdims=True)
    return mean(cube.light_dirs), mean(cube.view_dirs)


def load_material(fit_path, cube_path=None) -> Material:
    """The material of fit folder ``fit_path``.

    A residual needs the direction tables it is over: the fit's own
    (``view_dirs``, ``light_dirs``), else those of ``cube_path`` or of the
    cube the fit names in ``attrs.source``; when none can be had the
    residual is left out with a warning.
    """
    from ..store.cube import open_cube
    from ..store.fit import read_fit

    fit = read_fit(fit_path)
    pitch = fit.pitch_m
    if not pitch > 0:
        raise DataError(f"{fit_path}: attrs.pitch_m is {pitch!r}, must be positive")
    residual = None
    if fit.residual_rank and cube_path is None and fit.view_dirs is not None and fit.light_dirs is not None:
        # the fit carries the direction tables of its residual: no cube needed
        residual = Residual(fit.residual_s, fit.residual_h, build_lookup(fit.light_dirs, name="light_dirs"),
                            build_lookup(fit.view_dirs, name="view_dirs"))
    elif fit.residual_rank:
        source = cube_path or fit.attrs.get("source")
        cube = None
        if source and Path(source).exists():
            cube = open_cube(source)
        elif cube_path:
            raise DataError(f"{cube_path}: no such cube")
        if cube is None:
            log.warning("%s: cube %r not found; rendering without the residual", fit_path, source)
        else:
            k, V, L = fit.residual_h.shape
            if (cube.n_views, cube.n_lights) != (V, L):
                raise DataError(f"{cube.path}: {cube.n_views} views × {cube.n_lights} lights, "
                                f"the fit's residual_h has {V} × {L}")
            lights, views = cube_directions(cube)
            residual = Residual(fit.residual_s, fit.residual_h, build_lookup(lights, name="light_dirs"),
                                build_lookup(views, name="view_dirs"))
    return Material(fit.params, pitch, fit.cos_included, residual, name=Path(fit_path).name)


def _float16(name, a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    with np.errstate(over="ignore"):
        out = a.astype(np.float16)
    bad = ~np.isfinite(out)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"{name}[{', '.join(map(str, idx))}] = {a[idx]!r} is not finite in float16 (|x| ≤ 65504)")
    return out


def residual_maps(residual: Residual | None, rows: int, cols: int) -> dict[str, np.ndarray]:
    """Residual textures: ``residual_maps`` (3·G, rows, cols, 4) float16 with
    layer c·G + g = s[c, 4g..4g+3]; ``residual_basis`` (G, V, L, 4) float32
    with H_{4g..4g+3}; the two direction tables; ``groups`` G."""
    if residual is None:
        return {"groups": np.asarray(0)}
    s = np.asarray(residual.s, dtype=np.float64)
    h = np.asarray(residual.h, dtype=np.float64)
    k = residual.rank
    if k > MAX_RESIDUAL_RANK:
        raise DataError(f"residual_h: rank {k}, the viewer draws at most {MAX_RESIDUAL_RANK}")
    if s.shape != (rows, cols, 3, k):
        raise DataError(f"residual_s: shape {s.shape}, expected ({rows}, {cols}, 3, {k})")
    V, L = h.shape[1:]
    if (len(residual.views.directions), len(residual.lights.directions)) != (V, L):
        raise DataError(f"residual_h: {V} × {L} directions, tables have "
                        f"{len(residual.views.directions)} × {len(residual.lights.directions)}")
    if not np.isfinite(h).all():
        raise DataError(f"residual_h{list(map(int, np.argwhere(~np.isfinite(h))[0]))} is not finite")
    g = -(-k // 4)
    s_pad = np.zeros((rows, cols, 3, 4 * g))
    s_pad[..., :k] = s
    layers = np.moveaxis(s_pad.reshape(rows, cols, 3 * g, 4), 2, 0)  # (c·G + g, rows, cols, 4)
    h_pad = np.zeros((4 * g, V, L))
    h_pad[:k] = h
    basis = np.moveaxis(h_pad.reshape(g, 4, V, L), 1, -1).astype(np.float32)
    return {"residual_maps": _float16("residual_s", layers), "residual_basis": np.ascontiguousarray(basis),
            "light_triangles": residual.lights.table(), "view_triangles": residual.views.table(),
            "light_lookup": residual.lights.grid.astype(np.float32),
            "view_lookup": residual.views.grid.astype(np.float32), "groups": np.asarray(g)}


def material_maps(material: Material) -> dict[str, np.ndarray]:
    """Every array the shaders read, validated (see ``render.parameter_maps``)."""
    from .render import parameter_maps

    maps = parameter_maps(material.params)
    rows, cols = maps["rho_d"].shape[:2]
    maps.update(residual_maps(material.residual, rows, cols))
    return maps


def _texture(ctx, name, a):
    a = np.ascontiguousarray(a)
    dtype = "f2" if a.dtype == np.float16 else "f4"
    if name in ("lobes", "residual_maps", "residual_basis"):
        layers, h, w = a.shape[:3]
        return ctx.texture_array((w, h, layers), 4, a.tobytes(), dtype=dtype)
    h, w = a.shape[:2]
    comps = 1 if a.ndim == 2 else a.shape[2]
    return ctx.texture((w, h), comps, a.tobytes(), dtype=dtype)


_SAMPLERS = {  # uniform → (map name, filtered with the material)
    "rho_d_map": ("rho_d", True), "rho_s_map": ("rho_s", True), "lobe_maps": ("lobes", True),
    "residual_maps": ("residual_maps", True), "residual_basis": ("residual_basis", False),
    "light_lookup": ("light_lookup", False), "light_triangles": ("light_triangles", False),
    "view_lookup": ("view_lookup", False), "view_triangles": ("view_triangles", False),
}


def bind_material(ctx, prog, maps, objects, *, linear: bool, repeat: bool, cos_included: bool,
                  first_unit: int = 0) -> int:
    """Upload ``maps`` and bind them to ``prog``'s samplers; returns the next
    free texture unit.  Textures are appended to ``objects`` for release."""
    unit = first_unit
    for uniform, (name, filtered) in _SAMPLERS.items():
        if uniform not in prog:
            continue
        if name in maps:
            tex = _texture(ctx, name, maps[name])
        elif name in ("lobes", "residual_maps", "residual_basis"):
            tex = ctx.texture_array((1, 1, 1), 4, np.zeros(4, np.float32).tobytes(), dtype="f4")
        else:
            tex = ctx.texture((1, 1), 4, np.zeros(4, np.float32).tobytes(), dtype="f4")
        objects.append(tex)
        use_linear = filtered and linear
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR) if use_linear else (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x = tex.repeat_y = bool(repeat and filtered)
        tex.use(location=unit)
        prog[uniform].value = unit
        unit += 1
    for uniform, value in (("n_lobes", int(maps["n_lobes"])), ("residual_groups", int(maps["groups"])),
                           ("residual_layers", 3 * int(maps["groups"])), ("cos_included", bool(cos_included))):
        if uniform in prog:
            prog[uniform].value = value
    return unit

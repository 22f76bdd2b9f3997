"""A fitted material as the viewer draws it: parameter maps, basis, scale.

Every representation a fit holds is drawn by one shader: the Lafortune
lobes (none for a factorized or local fit) plus a tabulated basis in its
RGB form (:meth:`btfkit.reflectance.basis.BasisTerm.rgb_form`) — the
residual of a ``lafortune`` fit, the basis of a ``hybrid``, the whole BTF
of a ``factorized`` or ``local`` fit — with a basis per cluster and a
per-texel cluster map when the fit is clustered.  A ``guided`` fit's basis
is a factorization of the data whose interpolation between directions the
texel's lobes guide: value = g(ω) + Σ w·(s·H − g)(table), the shader
subtracting the lobes at the 9 table pairs it interpolates H over
(:attr:`Residual.guided`; the table directions as a small float32
texture, ``table_directions``).

:func:`material_maps` turns a :class:`Material` into the arrays uploaded as
textures (float16 parameter maps, float32 direction tables, an int32
cluster map) and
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
from ..geometry import mean_directions
from ..reflectance import LafortuneParams
from .residual import MAX_RESIDUAL_RANK, DirectionLookup, build_lookup, direction_cells, triangle_table

#: the fit models the viewer draws (``attrs.model`` of a fit)
MODELS = ("lafortune", "hybrid", "factorized", "local", "guided")

__all__ = ["Residual", "Material", "cube_directions", "load_material", "material_maps", "bind_material"]

log = logging.getLogger(__name__)


@dataclass
class Residual:
    """A tabulated basis in RGB form: s (rows, cols, C, k) per-texel
    coefficients; h (k, V, L) one basis for every texel, or (clusters, k, V,
    L) a basis per cluster with ``cluster`` (rows, cols) int the texel's
    cluster; the triangulated light and view direction tables H is over.

    ``guided``: the texel's lobes g guide the interpolation (model
    "guided"): the value is g(ω) + s·H(ω) − Σ w·g(table), with g evaluated
    at ``light_dirs`` (L, 3) / ``view_dirs`` (V, 3), the table directions as
    the fit stores them (default: the lookups' normalised ones)."""

    s: np.ndarray
    h: np.ndarray
    lights: DirectionLookup
    views: DirectionLookup
    cluster: np.ndarray | None = None
    guided: bool = False
    light_dirs: np.ndarray | None = None
    view_dirs: np.ndarray | None = None

    @property
    def rank(self) -> int:
        return int(np.shape(self.h)[-3])

    @property
    def n_clusters(self) -> int:
        return 1 if np.ndim(self.h) == 3 else int(np.shape(self.h)[0])

    @property
    def bases(self) -> np.ndarray:
        """h as (clusters, k, V, L)."""
        h = np.asarray(self.h, dtype=np.float64)
        return h[None] if h.ndim == 3 else h

    def table_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """(lights (L, 3), views (V, 3)) where a guided texel's lobes are
        evaluated: ``light_dirs``/``view_dirs``, else the lookups'."""
        return (self.lights.directions if self.light_dirs is None else np.asarray(self.light_dirs, np.float64),
                self.views.directions if self.view_dirs is None else np.asarray(self.view_dirs, np.float64))


@dataclass
class Material:
    """params (rows, cols); pitch_m the texel pitch; cos_included as the
    fitted cube; residual (the basis) or None; name for display; model the
    fit's ``attrs.model``."""

    params: LafortuneParams
    pitch_m: float
    cos_included: bool = True
    residual: Residual | None = None
    name: str = "material"
    model: str = "lafortune"

    def describe(self) -> str:
        """One line: the model and what is drawn of it."""
        parts = [f"{self.params.n_lobes} lobe{'s' if self.params.n_lobes != 1 else ''}"]
        if self.residual is not None:
            r = self.residual
            parts.append(f"basis rank {r.rank}" + (f" × {r.n_clusters} clusters" if r.n_clusters > 1 else ""))
        else:
            parts.append("no basis")
        return f"{self.model} ({', '.join(parts)})"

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
    return mean_directions(cube.light_dirs), mean_directions(cube.view_dirs)


def load_material(fit_path, cube_path=None) -> Material:
    """The material of fit folder ``fit_path``, whatever its model.

    A fit's basis (``fit.basis``: residual, hybrid basis, the whole BTF
    of a factorized or local fit, the lobe-guided factorization of a guided
    fit) is drawn in its RGB form from the direction tables the fit stores
    with it; a ``cube_path`` given as well
    must have as many views and lights.  Fits written before the tables
    travelled with the residual take them from ``cube_path`` or the cube
    named in ``attrs.source``; when none can be had the residual is left
    out with a warning.  A basis beyond ``MAX_RESIDUAL_RANK`` is refused
    with a :class:`DataError` naming the fit.
    """
    from ..store.cube import open_cube
    from ..store.fit import read_fit

    fit = read_fit(fit_path)
    pitch = fit.pitch_m
    if not pitch > 0:
        raise DataError(f"{fit_path}: attrs.pitch_m is {pitch!r}, must be positive")
    model = fit.model
    if model not in MODELS:
        raise DataError(f"{fit_path}: attrs.model is {model!r}, the viewer draws {', '.join(MODELS)}")
    if model in ("factorized", "local", "guided") and (fit.basis is None or not fit.basis.rank):
        raise DataError(f"{fit_path}: a {model} fit without a basis (no basis_h0)")
    if fit.residual_rank > MAX_RESIDUAL_RANK:
        raise DataError(f"{fit_path}: {model} fit of basis rank {fit.residual_rank} (RGB form), "
                        f"{fit.residual_rank - MAX_RESIDUAL_RANK} beyond the viewer's {MAX_RESIDUAL_RANK}")
    residual = None
    if fit.basis is not None:
        b = fit.basis
        s_rgb, h = b.rgb_form()
        if cube_path is not None:
            cube = open_cube(cube_path) if Path(cube_path).exists() else None
            if cube is None:
                raise DataError(f"{cube_path}: no such cube")
            if (cube.n_views, cube.n_lights) != h.shape[2:]:
                raise DataError(f"{cube.path}: {cube.n_views} views × {cube.n_lights} lights, "
                                f"the fit's basis has {h.shape[2]} × {h.shape[3]}")
        lights, views = build_lookup(b.light_dirs, name="light_dirs"), build_lookup(b.view_dirs, name="view_dirs")
        guide = dict(guided=model == "guided", light_dirs=b.light_dirs, view_dirs=b.view_dirs)
        if b.n_clusters == 1:
            residual = Residual(s_rgb, h[0], lights, views, **guide)
        else:
            residual = Residual(s_rgb, h, lights, views, b.cluster, **guide)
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
    return Material(fit.params, pitch, fit.cos_included, residual, name=Path(fit_path).name, model=model)


def _float16(name, a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    with np.errstate(over="ignore"):
        out = a.astype(np.float16)
    bad = ~np.isfinite(out)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"{name}[{', '.join(map(str, idx))}] = {float(a[idx])!r} is not finite in float16 "
                        "(|x| ≤ 65504)")
    return out


def residual_maps(residual: Residual | None, rows: int, cols: int, name: str = "residual") -> dict[str, np.ndarray]:
    """Basis textures: ``residual_maps`` (3·G, rows, cols, 4) float16 with
    layer c·G + g = s[c, 4g..4g+3]; ``residual_basis`` (clusters·G, V, L, 4)
    float32 with layer q·G + g = H_{q, 4g..4g+3} of cluster q;
    ``residual_cluster`` (rows, cols) int32 (all 0 with one cluster); the
    two direction tables and their cell tables (``*_cells``,
    :func:`.residual.direction_cells`); ``groups`` G and ``clusters``; for a guided basis
    ``guided`` and ``table_directions`` (2, max(L, V), 4) float32, row 0
    the light directions, row 1 the view directions, by index.  ``name``
    (the material) prefixes the errors."""
    if residual is None:
        return {"groups": np.asarray(0), "clusters": np.asarray(1)}
    s = np.asarray(residual.s, dtype=np.float64)
    h = residual.bases
    k = residual.rank
    n_cl = residual.n_clusters
    if k > MAX_RESIDUAL_RANK:
        raise DataError(f"{name}: basis rank {k} (RGB form), {k - MAX_RESIDUAL_RANK} beyond the viewer's "
                        f"{MAX_RESIDUAL_RANK}")
    if s.shape != (rows, cols, 3, k):
        raise DataError(f"{name}: residual_s shape {s.shape}, expected ({rows}, {cols}, 3, {k})")
    V, L = h.shape[2:]
    if (len(residual.views.directions), len(residual.lights.directions)) != (V, L):
        raise DataError(f"{name}: residual_h has {V} × {L} directions, tables have "
                        f"{len(residual.views.directions)} × {len(residual.lights.directions)}")
    if not np.isfinite(h).all():
        idx = list(map(int, np.argwhere(~np.isfinite(h))[0]))
        raise DataError(f"{name}: basis h{idx if n_cl > 1 else idx[1:]} is not finite")
    with np.errstate(over="ignore"):
        h32 = h.astype(np.float32)
    if not np.isfinite(h32).all():
        idx = list(map(int, np.argwhere(~np.isfinite(h32))[0]))
        raise DataError(f"{name}: basis h{idx if n_cl > 1 else idx[1:]} = {float(h[tuple(idx)])!r} overflows float32")
    if residual.cluster is None:
        if n_cl != 1:
            raise DataError(f"{name}: {n_cl} cluster bases but no cluster map")
        cluster = np.zeros((rows, cols), np.int32)
    else:
        cluster = np.asarray(residual.cluster)
        if cluster.shape != (rows, cols):
            raise DataError(f"{name}: cluster map shape {cluster.shape}, expected ({rows}, {cols})")
        if cluster.size and (cluster.min() < 0 or cluster.max() >= n_cl):
            bad = tuple(int(i) for i in np.argwhere((cluster < 0) | (cluster >= n_cl))[0])
            raise DataError(f"{name}: cluster{list(bad)} = {cluster[bad]}, outside 0..{n_cl - 1}")
        cluster = cluster.astype(np.int32)
    g = -(-k // 4)
    s_pad = np.zeros((rows, cols, 3, 4 * g), np.float16)
    s_pad[..., :k] = _float16(f"{name}: residual_s", s)
    layers = np.moveaxis(s_pad.reshape(rows, cols, 3 * g, 4), 2, 0)  # (c·G + g, rows, cols, 4)
    h_pad = np.zeros((n_cl, 4 * g, V, L), np.float32)
    h_pad[:, :k] = h32
    basis = np.moveaxis(h_pad.reshape(n_cl * g, 4, V, L), 1, -1)  # (q·G + g, V, L, 4)
    maps = {"residual_maps": np.ascontiguousarray(layers), "residual_basis": np.ascontiguousarray(basis),
            "residual_cluster": np.ascontiguousarray(cluster),
            "light_triangles": triangle_table(residual.lights), "view_triangles": triangle_table(residual.views),
            "light_cells": direction_cells(residual.lights), "view_cells": direction_cells(residual.views),
            "groups": np.asarray(g),
            "clusters": np.asarray(n_cl), "guided": np.asarray(bool(residual.guided))}
    if residual.guided:
        ld, vd = residual.table_directions()
        if ld.shape != (L, 3) or vd.shape != (V, 3) or not (np.isfinite(ld).all() and np.isfinite(vd).all()):
            raise DataError(f"{name}: guide table directions {ld.shape} / {vd.shape}, expected finite "
                            f"({L}, 3) / ({V}, 3)")
        table = np.zeros((2, max(L, V), 4), np.float32)
        table[0, :L, :3], table[1, :V, :3] = ld, vd
        maps["table_directions"] = table
    return maps


def material_maps(material: Material) -> dict[str, np.ndarray]:
    """Every array the shaders read, validated (see ``render.parameter_maps``)."""
    from .render import parameter_maps

    maps = parameter_maps(material.params)
    rows, cols = maps["rho_d"].shape[:2]
    maps.update(residual_maps(material.residual, rows, cols, material.name))
    return maps


def _texture(ctx, name, a):
    a = np.ascontiguousarray(a)
    dtype = {np.dtype(np.float16): "f2", np.dtype(np.int32): "i4"}.get(a.dtype, "f4")
    if name in ("lobes", "residual_maps", "residual_basis"):
        layers, h, w = a.shape[:3]
        return ctx.texture_array((w, h, layers), 4, a.tobytes(), dtype=dtype)
    h, w = a.shape[:2]
    comps = 1 if a.ndim == 2 else a.shape[2]
    return ctx.texture((w, h), comps, a.tobytes(), dtype=dtype)


_SAMPLERS = {  # uniform → (map name, filtered with the material)
    "rho_d_map": ("rho_d", True), "rho_s_map": ("rho_s", True), "lobe_maps": ("lobes", True),
    "residual_maps": ("residual_maps", True), "residual_basis": ("residual_basis", False),
    "light_cells": ("light_cells", False), "light_triangles": ("light_triangles", False),
    "view_cells": ("view_cells", False), "view_triangles": ("view_triangles", False),
    "lobe_blend": ("lobe_blend", False),  # read by texelFetch at the footprint's first tap
    "residual_cluster": ("residual_cluster", False),  # integer ids: always nearest, read by texelFetch
    "table_directions": ("table_directions", False),  # guided only
}


def bind_material(ctx, prog, maps, objects, *, linear: bool, repeat: bool, cos_included: bool,
                  first_unit: int = 0) -> int:
    """Upload ``maps`` and bind them to ``prog``'s samplers; returns the next
    free texture unit.  Textures are appended to ``objects`` for release."""
    unit = first_unit
    if "residual_basis" in maps:
        layers = len(maps["residual_basis"])
        limit = int(ctx.info["GL_MAX_ARRAY_TEXTURE_LAYERS"])
        if layers > limit:
            raise DataError(f"basis: {int(maps['clusters'])} clusters × {int(maps['groups'])} groups = {layers} "
                            f"texture layers, this GL allows {limit} (GL_MAX_ARRAY_TEXTURE_LAYERS)")
    for uniform, (name, filtered) in _SAMPLERS.items():
        if uniform not in prog:
            continue
        if name in maps:
            tex = _texture(ctx, name, maps[name])
        elif name in ("lobes", "residual_maps", "residual_basis"):
            tex = ctx.texture_array((1, 1, 1), 4, np.zeros(4, np.float32).tobytes(), dtype="f4")
        elif name == "residual_cluster":  # an isampler2D needs an integer texture
            tex = ctx.texture((1, 1), 1, np.zeros(1, np.int32).tobytes(), dtype="i4")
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
                           ("residual_layers", 3 * int(maps["groups"])),
                           ("residual_clusters", int(maps.get("clusters", 1))), ("cos_included", bool(cos_included)),
                           ("material_linear", bool(linear)), ("material_repeat", bool(repeat))):
        if uniform in prog:
            prog[uniform].value = value
    return unit

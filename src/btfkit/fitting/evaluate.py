"""The BTF a fit represents, at any directions.

Every representation the fitting writes is one sum (docs/fitting.md,
Reconstruct)::

    BTF(x, ω_i, ω_r) = btf_value(params(x), ω_i, ω_r)  +  h(ω_i) · Σ_k s_k(x)·H_k(ω_i, ω_r)

— the Lafortune lobes of :mod:`btfkit.reflectance.lafortune` (cos θ_i
applied when the fit's cube included it; zero for a ``factorized`` or
``local`` fit, whose maps are zero with no lobes) plus the tabulated basis
of :mod:`btfkit.reflectance.basis` (already in the cube's units), with
h = [ω_i,z > 0] when ``cos_included`` and h = 1 otherwise: the rule of the
viewer's shader (``viewer/shaders/material.glsl``), so that a
reconstruction and a render agree.

A ``guided`` fit is the one exception: its basis is a factorization of
the data itself, and the texel's lobes g = btf_value(params) (ρ_d = 0)
guide its interpolation between table directions::

    BTF(x, ω_i, ω_r) = g_x(ω_i, ω_r) + h(ω_i) · Σ_a Σ_b w_a(ω_i) w_b(ω_r) [(s·H)_x[v_b, l_a] − g_x(L_a, V_b)]

with w_a, l_a the light-triangle weights and indices of ω_i over the
basis's light directions, w_b, v_b the view ones (the weights that
interpolate H), and L_a, V_b those table directions as the fit stores
them.  At a table pair the weights are (1, 0, 0) and the value is the
table entry (s·H)[v, l] itself; in between the analytic lobe places the
highlight that the interpolation of a table cannot.  The fitting scores
its held-out directions with the same correction
(the factorization's tile matrices with ``guide``).

H is known at its table directions; where a requested direction equals a
table direction (to :data:`MATCH_TOLERANCE`, the float32 resolution the
tables are stored at) the table entry is used as it is, elsewhere it is
interpolated between table directions as the viewer does
(:func:`btfkit.geometry.interpolation.interpolate_basis`).  The
triangulations and the interpolated basis are computed once per set of
requested directions (:class:`Evaluator`), then texels are combined a
block of rows at a time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError, DataError, FormatError
from ..geometry import bonn81, mean_directions
from ..geometry.interpolation import build_lookup, interpolate_basis, interpolation_weights
from ..reflectance import btf_value
from ..reflectance.basis import BasisTerm, basis_term, table_values
from ..store.fit import FitResult, read_fit

__all__ = [
    "MATCH_TOLERANCE",
    "BLOCK_BYTES",
    "Evaluator",
    "evaluate",
    "evaluate_at_table",
    "table_directions",
    "directions_named",
    "reconstruct",
    "fit_basis",
    "load_fit",
]

#: A requested direction within this (largest component difference) of a
#: table direction is that direction: the tables are stored as float32, so
#: the same direction given in float64 differs by up to ~6e-8.
MATCH_TOLERANCE = 1e-6

#: Working memory of one block of texel rows (float64 intermediates).
BLOCK_BYTES = 64 << 20


def load_fit(fit) -> FitResult:
    """``fit`` itself if a FitResult, else :func:`read_fit` of the folder."""
    return fit if isinstance(fit, FitResult) else read_fit(fit)


def _source_cube(fit: FitResult):
    """The cube the fit names in attrs.source, opened, or None."""
    from ..store.cube import open_cube

    source = fit.attrs.get("source")
    if not source or not Path(str(source)).exists():
        return None
    return open_cube(source)


def fit_basis(fit: FitResult, cube=None) -> BasisTerm | None:
    """The fit's tabulated basis with its direction tables, or None.

    A residual stored without its tables (older fits) takes them from
    ``cube`` (a BtfCube), else from the cube in attrs.source; DataError when
    neither exists (the residual cannot be placed)."""
    if fit.basis is not None:
        return fit.basis
    if not fit.residual_rank:
        return None
    cube = cube if cube is not None else _source_cube(fit)
    if cube is None:
        raise DataError(f"fit residual of rank {fit.residual_rank} has no direction tables and its source cube "
                        f"{fit.attrs.get('source')!r} is not there")
    k, V, L = np.shape(fit.residual_h)
    if (cube.n_views, cube.n_lights) != (V, L):
        raise DataError(f"{cube.path}: {cube.n_views} views × {cube.n_lights} lights, the fit's residual_h has {V} × {L}")
    return basis_term(fit.residual_s, fit.residual_h, mean_directions(cube.view_dirs), mean_directions(cube.light_dirs))


def table_directions(fit, cube=None) -> tuple[np.ndarray, np.ndarray]:
    """(view_dirs (V, 3), light_dirs (L, 3)): the fit's own directions.

    Those of its basis; for a fit without one (pure Lafortune lobes), those
    of ``cube`` or of the cube named in attrs.source when it exists, else
    the Bonn 81 sampling."""
    fit = load_fit(fit)
    b = fit_basis(fit, cube)
    if b is not None:
        return b.view_dirs, b.light_dirs
    cube = cube if cube is not None else _source_cube(fit)
    if cube is not None:
        return mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
    d = bonn81().vectors
    return d, d


def _directions(name: str, d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim == 1 and d.shape == (3,):
        d = d[None]
    if d.ndim != 2 or d.shape[1] != 3 or len(d) == 0:
        raise DataError(f"{name}: shape {d.shape}, expected (N ≥ 1, 3)")
    if not np.isfinite(d).all():
        raise DataError(f"{name}[{int(np.argwhere(~np.isfinite(d))[0, 0])}] is not finite")
    off = np.abs(np.linalg.norm(d, axis=1) - 1.0)
    if off.max() > 1e-4:
        i = int(np.argmax(off))
        raise DataError(f"{name}[{i}] = {tuple(float(x) for x in d[i])} is not a unit vector")
    return d


def _match(dirs: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Table index of each direction, −1 where none is within MATCH_TOLERANCE."""
    dist, j = cKDTree(table).query(dirs, p=np.inf, distance_upper_bound=MATCH_TOLERANCE)
    return np.where(np.isfinite(dist), j, -1).astype(np.int64)


def _interpolated(term: BasisTerm, views: np.ndarray, lights: np.ndarray, lookups) -> BasisTerm:
    """The same term tabulated at views × lights, H interpolated between its
    table directions (``lookups`` = (light lookup, view lookup)), every
    basis function of every group and cluster in one pass."""
    n_cl, ranks = term.n_clusters, term.ranks
    h = np.concatenate([np.asarray(x, np.float64) for x in term.h], axis=1)  # (n_cl, K, V, L)
    K, V, L = h.shape[1:]
    wi = np.broadcast_to(lights[None], (len(views), len(lights), 3))
    wr = np.broadcast_to(views[:, None], (len(views), len(lights), 3))
    hi = interpolate_basis(h.reshape(n_cl * K, V, L), lookups[0], lookups[1], wi, wr)  # (V', L', n_cl·K)
    hi = np.moveaxis(hi.reshape(len(views), len(lights), n_cl, K), (2, 3), (0, 1))
    hs = tuple(hi[:, k0:k0 + k] for k0, k in zip(np.cumsum((0,) + ranks[:-1]), ranks))
    return BasisTerm(term.transform, term.groups, hs, term.s, term.cluster, views, lights)


def _interpolate_table(table: np.ndarray, weights) -> np.ndarray:
    """A per-texel table (r, c, V, L, 3) at requested directions: (V', L',
    r, c, 3) = Σ_a Σ_b w_a·w_b·table[:, :, v_b, l_a] for ``weights`` = (light
    indices (L', 3), light weights, view indices (V', 3), view weights) —
    the interpolation H gets, applied to another table over its directions."""
    li, lw, vi, vw = weights
    out = np.zeros((len(vi), len(li)) + table.shape[:2] + table.shape[4:])
    for a in range(3):
        for b in range(3):
            w = lw[None, :, a] * vw[:, None, b]  # (V', L')
            at = np.moveaxis(table[:, :, vi[:, None, b], li[None, :, a]], (2, 3), (0, 1))  # (V', L', r, c, 3)
            out += w[:, :, None, None, None] * at
    return out


def _whole(i: np.ndarray, n: int):
    """None (the whole table, in its order) when ``i`` is 0..n−1, else ``i``."""
    return None if np.array_equal(i, np.arange(n)) else i


class Evaluator:
    """The represented BTF of ``fit`` at view_dirs (V', 3) × light_dirs
    (L', 3), prepared once: ``ev(rows, cols)`` gives (V', L', r, c, 3).

    ``cube``: where a residual stored without direction tables takes them
    (default: the fit's source cube); ``block_bytes``: working memory of a
    block of rows.  A ``guided`` fit's lobes guide the interpolation of its
    basis (module doc).
    """

    def __init__(self, fit, view_dirs, light_dirs, *, cube=None, block_bytes: int = BLOCK_BYTES):
        self.fit = load_fit(fit)
        self.view_dirs = _directions("view_dirs", view_dirs)
        self.light_dirs = _directions("light_dirs", light_dirs)
        self.block_bytes = int(block_bytes)
        p = self.fit.params
        self.rows, self.cols = np.shape(p.rho_d)[:2]
        self.cos_included = self.fit.cos_included
        # the lobes contribute unless there are none and ρ_d is zero everywhere
        self._lobes = bool(p.n_lobes > 0 and np.any(p.rho_s)) or bool(np.any(p.rho_d))
        basis = fit_basis(self.fit, cube)
        self.guided = self.fit.model == "guided"
        if self.guided and (basis is None or not basis.rank):
            raise DataError("a guided fit without a basis (no basis_h0): the lobes only guide a basis")
        self.basis, self._pieces = None, []
        if basis is not None and basis.rank:
            if basis.shape != (self.rows, self.cols):
                raise DataError(f"basis is {basis.shape} texels, the parameter maps {(self.rows, self.cols)}")
            vi, li = _match(self.view_dirs, basis.view_dirs), _match(self.light_dirs, basis.light_dirs)
            self.basis = basis
            self._pieces = self._basis_pieces(basis, vi, li)
        # h of the module doc: the basis only where ω_i,z > 0 when cos θ_i is included
        self._light_gate = (self.light_dirs[:, 2] > 0.0) if self.cos_included else None

    def _basis_pieces(self, basis: BasisTerm, vi: np.ndarray, li: np.ndarray) -> list:
        """(requested views, requested lights, term, table views, table
        lights, weights) covering views × lights: the pairs whose view and
        light both lie on the table read it (table_values with indices), the
        rest from the basis interpolated there (one triangulation of each
        table); for a guided fit ``weights`` are those interpolation weights
        (:func:`_interpolate_table`), which the table lobes get too."""
        on_v, on_l = np.flatnonzero(vi >= 0), np.flatnonzero(li >= 0)
        off_v, off_l = np.flatnonzero(vi < 0), np.flatnonzero(li < 0)
        V, L = len(self.view_dirs), len(self.light_dirs)
        pieces = []
        if len(on_v) and len(on_l):
            pieces.append((_whole(on_v, V), _whole(on_l, L), basis,
                           _whole(vi[on_v], len(basis.view_dirs)), _whole(li[on_l], len(basis.light_dirs)), None))
        if len(off_v) or len(off_l):
            lookups = (build_lookup(basis.light_dirs, name="light_dirs"), build_lookup(basis.view_dirs, name="view_dirs"))
            for pv, pl in ((on_v, off_l), (off_v, np.arange(L))):
                if len(pv) and len(pl):
                    term = _interpolated(basis, self.view_dirs[pv], self.light_dirs[pl], lookups)
                    weights = None
                    if self.guided:
                        weights = (*interpolation_weights(lookups[0], self.light_dirs[pl]),
                                   *interpolation_weights(lookups[1], self.view_dirs[pv]))
                    pieces.append((_whole(pv, V), _whole(pl, L), term, None, None, weights))
        return pieces

    @property
    def shape(self) -> tuple:
        """(V', L', rows, cols, 3) of the whole texture."""
        return (len(self.view_dirs), len(self.light_dirs), self.rows, self.cols, 3)

    def block_rows(self, n_cols: int) -> int:
        """Texel rows per block so a block's intermediates fit block_bytes."""
        per_texel = len(self.view_dirs) * len(self.light_dirs) * 4
        if self.guided:  # the texel's lobes at every table pair
            per_texel += len(self.basis.view_dirs) * len(self.basis.light_dirs)
        per_row = max(1, n_cols) * per_texel * 3 * 8
        return max(1, self.block_bytes // per_row)

    def __call__(self, rows=slice(None), cols=slice(None)) -> np.ndarray:
        row_idx = np.arange(self.rows)[rows]
        col_idx = np.arange(self.cols)[cols]
        if row_idx.ndim != 1 or col_idx.ndim != 1:
            raise DataError(f"rows {rows!r} / cols {cols!r}: expected slices or 1-D index arrays")
        V, L = len(self.view_dirs), len(self.light_dirs)
        out = np.zeros((V, L, len(row_idx), len(col_idx), 3))
        step = self.block_rows(len(col_idx))
        for b0 in range(0, len(row_idx), step):
            out[:, :, b0:b0 + step] = self._block(row_idx[b0:b0 + step], cols)
        return out

    def _block(self, row_idx: np.ndarray, cols) -> np.ndarray:
        V, L = len(self.view_dirs), len(self.light_dirs)
        # a contiguous run of rows as a slice: views, not copies
        r = slice(int(row_idx[0]), int(row_idx[-1]) + 1) if np.all(np.diff(row_idx) == 1) else row_idx
        n_cols = len(np.arange(self.cols)[cols])
        values = np.zeros((V, L, len(row_idx), n_cols, 3))
        if self._lobes:
            p = self.fit.params[r, cols][:, :, None, None]  # texel shape (r, c, 1, 1)
            f = btf_value(p, self.light_dirs[None, :, :], self.view_dirs[:, None, :], cos_included=self.cos_included)
            values += np.moveaxis(f, (0, 1), (2, 3))  # (r, c, V', L', 3) → (V', L', r, c, 3)
        gate = self._light_gate
        table_lobes = None
        for pv, pl, term, tv, tl, weights in self._pieces:
            b = table_values(term[r, cols], views=tv, lights=tl)  # (|pv|, |pl|, r, c, 3)
            on_table = self.guided and weights is None  # g(ω) − g(table) = 0: the table entry itself
            if self.guided and weights is not None and self._lobes:
                if table_lobes is None:
                    table_lobes = self._table_lobes(r, cols)
                b = b - _interpolate_table(table_lobes, weights)
            if gate is not None:
                b = b * (gate if pl is None else gate[pl])[None, :, None, None, None]
            at = (...,) if pv is None and pl is None else \
                np.ix_(np.arange(V) if pv is None else pv, np.arange(L) if pl is None else pl)
            if on_table:
                values[at] = b
            else:
                values[at] += b
        return values

    def _table_lobes(self, r, cols) -> np.ndarray:
        """g_x(L, V) of a guided fit: the texels' lobes at every table pair
        of the basis, (r, c, V, L, 3), at the directions as stored."""
        p = self.fit.params[r, cols][:, :, None, None]
        return btf_value(p, self.basis.light_dirs[None, :, :], self.basis.view_dirs[:, None, :],
                         cos_included=self.cos_included)


def evaluate(fit, view_dirs, light_dirs, rows=slice(None), *, cols=slice(None), cube=None,
             block_bytes: int = BLOCK_BYTES) -> np.ndarray:
    """(V', L', r, cols, 3) float64: the BTF ``fit`` (a fit folder or a
    FitResult) represents, seen from ``view_dirs`` (V', 3) under
    ``light_dirs`` (L', 3) (unit vectors in the sample frame), for texel
    ``rows`` (and ``cols``); see the module doc.  For many calls at the same
    directions make one :class:`Evaluator`."""
    return Evaluator(fit, view_dirs, light_dirs, cube=cube, block_bytes=block_bytes)(rows, cols)


def evaluate_at_table(fit, rows=slice(None), *, cols=slice(None), cube=None) -> np.ndarray:
    """:func:`evaluate` at the fit's own directions (:func:`table_directions`)."""
    fit = load_fit(fit)
    views, lights = table_directions(fit, cube)
    return evaluate(fit, views, lights, rows, cols=cols, cube=cube)


def directions_named(fit, spec: str, cube=None) -> tuple[np.ndarray, np.ndarray]:
    """(view_dirs, light_dirs) named by ``spec``: "fit" (the fit's own,
    :func:`table_directions`), "bonn81" (81 × 81), or the path of a cube
    (its directions as distant ones: the normalised mean over its texels)."""
    from ..store.cube import open_cube

    fit = load_fit(fit)
    if spec == "fit":
        return table_directions(fit, cube)
    if spec == "bonn81":
        d = bonn81().vectors
        return d, d
    if not Path(spec).exists():
        raise ConfigError(f"--directions {spec!r}: expected 'fit', 'bonn81' or an existing cube folder")
    other = open_cube(spec)
    return mean_directions(other.view_dirs), mean_directions(other.light_dirs)


def reconstruct(fit, out, directions: str = "fit", *, tile: int = 32, progress=None, source: str | None = None,
                block_bytes: int = 256 << 20):
    """Write the BTF ``fit`` (folder or FitResult) represents as a cube at
    ``out``, at :func:`directions_named` ``directions``; returns the opened
    cube.

    Streams a stripe of ``tile`` texel rows at a time (split into runs of
    whole tiles so one run's float64 values stay within ``block_bytes``),
    calling ``progress(done, total)`` per run; the cube is written to a
    temporary folder and renamed into place only when complete.  Its mask
    marks lights below the horizon shadowed and views below it unseen; its
    attrs carry the fit's working_space, cos_included and pitch_m, source
    ``source`` (default "reconstruct:FIT"), representation (the fit's model).
    """
    from ..store.cube import MASK_SHADOWED, MASK_UNSEEN, create_cube

    fit_path = None if isinstance(fit, FitResult) else Path(fit)
    fit = load_fit(fit)
    out = Path(out)
    if fit_path is not None and out.resolve() == fit_path.resolve():
        raise ConfigError(f"--out {out}: is the fit folder itself")
    if int(tile) < 1:
        raise ConfigError(f"--tile must be ≥ 1, got {tile}")
    for key in ("working_space", "cos_included"):
        if key not in fit.attrs:
            raise FormatError(f"{fit_path or 'fit'}: attrs.{key} missing; the cube must state it")
    views, lights = directions_named(fit, directions)
    ev = Evaluator(fit, views, lights)
    V, L, R, C, _ = ev.shape
    mask = np.zeros((V, L), np.uint8)
    mask[:, lights[:, 2] <= 0.0] |= MASK_SHADOWED
    mask[views[:, 2] <= 0.0, :] |= MASK_UNSEEN
    b = ev.basis
    attrs = {
        "working_space": fit.attrs["working_space"],
        "cos_included": bool(fit.attrs["cos_included"]),
        "pitch_m": float(fit.attrs.get("pitch_m", 0.0)),
        "source": source or f"reconstruct:{fit_path if fit_path is not None else 'FitResult'}",
        "representation": fit.model,
        "n_lobes": int(fit.params.n_lobes),
        "basis_rank": 0 if b is None else int(b.rank),
        "directions": directions if directions in ("fit", "bonn81") else str(directions),
    }
    with create_cube(out, (V, L, R, C, 3), tile=tile, attrs=attrs) as w:
        t = w.tile
        per_tile = V * L * t * t * 3 * 8
        width = max(1, int(block_bytes) // per_tile) * t
        runs = [(r0, c0) for r0 in range(0, R, t) for c0 in range(0, C, width)]
        for i, (r0, c0) in enumerate(runs):
            r1, c1 = min(r0 + t, R), min(c0 + width, C)
            values = ev(slice(r0, r1), slice(c0, c1))
            w.write_tile(r0, c0, values.astype(np.float32),
                         np.ascontiguousarray(np.broadcast_to(mask[:, :, None, None], (V, L, r1 - r0, c1 - c0))))
            del values
            if progress:
                progress(i + 1, len(runs))
        w.write_directions(views, lights)
    from ..store.cube import open_cube

    return open_cube(out)

"""Tabulated bases: BTF ≈ Σ_k s_k(x)·H_k(ω_i, ω_r), one source of truth.

A :class:`BasisTerm` is the factorized part of every representation the
fitting writes: the whole BTF of a ``factorized`` or ``local`` fit, the
residual of a ``lafortune`` fit, the basis of a ``hybrid``.  In the
decorrelated colour space d = M·rgb (M = :attr:`BasisTerm.transform`, the
identity for per-channel bases), channel j of group g is

    d_j(x, ω_i, ω_r) = Σ_k s_g[x, j, k] · H_g[c(x), k](ω_i, ω_r),

with c(x) the texel's cluster (0 for a single, global basis: Müller et
al., "Compression and real-time rendering of measured BTFs using local
PCA", VMV 2003, for clusters; the Bonn group's DFMF, which keeps one basis
per decorrelated channel, for groups; btfkit's own colour spaces use an
orthonormal transform).  H is tabulated at the measured
view × light directions (``view_dirs``, ``light_dirs``) and evaluated
between them by :mod:`btfkit.geometry.interpolation`, as the shaders do.

Every consumer (CPU evaluation, reconstruction, viewer, DFMF export) first
takes :meth:`BasisTerm.rgb_form`: because the colour transform is linear,
rgb_c = Σ_j (M⁻¹)_cj d_j is again a sum over the same basis functions,
with coefficients mixed per texel, so one RGB form (coefficients (R, C, 3,
K), bases (clusters, K, V, L), K = Σ_g k_g) draws them all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..geometry.interpolation import build_lookup, interpolate_basis

__all__ = [
    "MAX_RANK",
    "IDENTITY",
    "LUMA_CHROMA",
    "COLOUR_SPACES",
    "BasisTerm",
    "basis_term",
    "table_values",
    "interpolated_values",
]

#: Most basis functions (of the RGB form, every group's together) a
#: representation may have: what the viewer's shaders draw (4 per RGBA
#: texture layer, 8 layers), so the fitting never chooses what cannot be drawn.
MAX_RANK = 32

#: per-channel bases: no colour decorrelation
IDENTITY = np.eye(3)

#: An orthonormal opponent colour transform: an achromatic channel
#: (R + G + B)/√3 and two colour differences (R − G)/√2 and
#: (R + G − 2B)/√6 (the opponent axes of Ohta, Kanade & Sakai, "Color
#: information for region segmentation", CGIP 13, 1980, normalised).  Most
#: of a material's directional variation is achromatic, so the differences
#: need fewer basis functions; and because the transform is orthonormal,
#: the squared RGB error of a representation is the sum of its groups'
#: errors, so every split of ranks between the groups is scored exactly
#: from one factorization per group.
LUMA_CHROMA = np.array([
    [1.0, 1.0, 1.0],
    [1.0, -1.0, 0.0],
    [1.0, 1.0, -2.0],
]) / np.sqrt([[3.0], [2.0], [6.0]])

#: colour space name → (transform, groups of decorrelated channels)
COLOUR_SPACES = {
    "rgb": (IDENTITY, ((0, 1, 2),)),
    "luma-chroma": (LUMA_CHROMA, ((0,), (1, 2))),
}


@dataclass
class BasisTerm:
    """Σ_k s·H in a decorrelated colour space (see the module doc).

    transform (3, 3) M with d = M·rgb; groups: decorrelated channel indices
    per group (together a permutation of 0..2); h[g] (clusters, k_g, V, L);
    s[g] (rows, cols, len(groups[g]), k_g); cluster (rows, cols) int32;
    view_dirs (V, 3), light_dirs (L, 3): the table's directions.
    """

    transform: np.ndarray
    groups: tuple
    h: tuple
    s: tuple
    cluster: np.ndarray
    view_dirs: np.ndarray
    light_dirs: np.ndarray

    def __post_init__(self):
        self.transform = np.asarray(self.transform, np.float64)
        self.groups = tuple(tuple(int(c) for c in g) for g in self.groups)
        self.h = tuple(np.asarray(h) for h in self.h)
        self.s = tuple(np.asarray(s) for s in self.s)
        self.cluster = np.asarray(self.cluster, np.int32)
        self.view_dirs = np.asarray(self.view_dirs, np.float64)
        self.light_dirs = np.asarray(self.light_dirs, np.float64)
        self.validate()

    def validate(self) -> None:
        """Raise DataError unless every array fits the others."""
        if self.transform.shape != (3, 3) or not np.isfinite(self.transform).all():
            raise DataError(f"basis transform: shape {self.transform.shape}, expected a finite 3 × 3")
        if abs(np.linalg.det(self.transform)) < 1e-9:
            raise DataError("basis transform is singular")
        if sorted(c for g in self.groups for c in g) != [0, 1, 2]:
            raise DataError(f"basis groups {self.groups} are not a partition of channels 0, 1, 2")
        if not (len(self.h) == len(self.s) == len(self.groups)):
            raise DataError(f"basis: {len(self.groups)} groups, {len(self.h)} bases, {len(self.s)} coefficient maps")
        V, L = len(self.view_dirs), len(self.light_dirs)
        R, C = self.cluster.shape
        for i, (g, h, s) in enumerate(zip(self.groups, self.h, self.s)):
            if h.ndim != 4 or h.shape[2:] != (V, L) or h.shape[0] != self.n_clusters:
                raise DataError(f"basis h[{i}]: shape {h.shape}, expected ({self.n_clusters}, k, {V}, {L})")
            if s.shape != (R, C, len(g), h.shape[1]):
                raise DataError(f"basis s[{i}]: shape {s.shape}, expected ({R}, {C}, {len(g)}, {h.shape[1]})")
        if self.cluster.size and (self.cluster.min() < 0 or self.cluster.max() >= self.n_clusters):
            raise DataError(f"basis cluster map: values outside 0..{self.n_clusters - 1}")

    @property
    def n_clusters(self) -> int:
        return int(self.h[0].shape[0]) if self.h else 1

    @property
    def ranks(self) -> tuple:
        """k_g per group."""
        return tuple(int(h.shape[1]) for h in self.h)

    @property
    def rank(self) -> int:
        """K = Σ_g k_g, the basis functions of the RGB form."""
        return int(sum(self.ranks))

    @property
    def shape(self) -> tuple:
        return tuple(self.cluster.shape)

    def floats_per_texel(self) -> float:
        """Coefficients per texel (plus its cluster index when clustered)."""
        n = sum(len(g) * k for g, k in zip(self.groups, self.ranks))
        return float(n + (1 if self.n_clusters > 1 else 0))

    def basis_floats(self) -> int:
        """Floats of the shared tables H (every cluster, every group)."""
        return int(sum(h[:, :, :, :].size for h in self.h))

    def rgb_form(self) -> tuple[np.ndarray, np.ndarray]:
        """(s_rgb (rows, cols, 3, K), h (clusters, K, V, L)): the same values
        as per-channel coefficients on the concatenated bases (module doc)."""
        inv = np.linalg.inv(self.transform)
        R, C = self.shape
        s_rgb = np.zeros((R, C, 3, self.rank))
        k0 = 0
        for g, s in zip(self.groups, self.s):
            k = s.shape[-1]
            # rgb_c += Σ_{j in g} inv[c, j] · s[..., j, k]
            s_rgb[..., k0:k0 + k] = np.einsum("cj,rxjk->rxck", inv[:, list(g)], np.asarray(s, np.float64))
            k0 += k
        h = np.concatenate([np.asarray(h, np.float64) for h in self.h], axis=1) if self.h else np.zeros((1, 0) + (len(self.view_dirs), len(self.light_dirs)))
        return s_rgb, h

    def __getitem__(self, index) -> "BasisTerm":
        """The term of a texel window: ``term[r0:r1, c0:c1]`` (bases shared)."""
        return BasisTerm(self.transform, self.groups, self.h, tuple(s[index] for s in self.s),
                         self.cluster[index], self.view_dirs, self.light_dirs)


def basis_term(s_rgb, h, view_dirs, light_dirs, cluster=None) -> BasisTerm:
    """A per-channel term from RGB coefficients (rows, cols, 3, k) and
    bases (k, V, L) or (clusters, k, V, L)."""
    h = np.asarray(h)
    if h.ndim == 3:
        h = h[None]
    s_rgb = np.asarray(s_rgb)
    cluster = np.zeros(s_rgb.shape[:2], np.int32) if cluster is None else cluster
    return BasisTerm(IDENTITY, ((0, 1, 2),), (h,), (s_rgb,), cluster, view_dirs, light_dirs)


def table_values(term: BasisTerm, rows=slice(None), views=None, lights=None) -> np.ndarray:
    """Values (V', L', r, cols, 3) of the term at its own table directions
    (no interpolation), for texel rows ``rows``; ``views``/``lights`` pick
    table indices (default: all)."""
    s_rgb, h = term.rgb_form()
    s_rgb = s_rgb[rows]
    cl = term.cluster[rows]
    if views is not None:
        h = h[:, :, np.asarray(views)]
    if lights is not None:
        h = h[:, :, :, np.asarray(lights)]
    return _combine(s_rgb, cl, h)


def _combine(s_rgb, cl, h) -> np.ndarray:
    """Σ_k s_rgb[x, c, k]·h[cl(x), k, v, l] → (V, L, r, cols, 3)."""
    r, cols = cl.shape
    out = np.zeros(h.shape[2:] + (r, cols, 3))
    for c in np.unique(cl):
        inside = cl == c
        vals = np.einsum("tck,kvl->vltc", s_rgb[inside], h[c])
        out[:, :, inside] = vals
    return out


def interpolated_values(term: BasisTerm, views, lights, rows=slice(None), *, lookups=None) -> np.ndarray:
    """Values (V', L', r, cols, 3) at any directions ``views`` (V', 3) and
    ``lights`` (L', 3), the bases interpolated between their table
    directions as the viewer does.  ``lookups`` = (light lookup, view
    lookup) to reuse triangulations."""
    views = np.asarray(views, np.float64).reshape(-1, 3)
    lights = np.asarray(lights, np.float64).reshape(-1, 3)
    if lookups is None:
        lookups = (build_lookup(term.light_dirs, name="light_dirs"), build_lookup(term.view_dirs, name="view_dirs"))
    s_rgb, h = term.rgb_form()
    n_cl, K, V, L = h.shape
    wi = np.broadcast_to(lights[None], (len(views), len(lights), 3))
    wr = np.broadcast_to(views[:, None], (len(views), len(lights), 3))
    hi = interpolate_basis(h.reshape(n_cl * K, V, L), lookups[0], lookups[1], wi, wr)  # (V', L', n_cl·K)
    hi = np.moveaxis(hi.reshape(len(views), len(lights), n_cl, K), (2, 3), (0, 1))
    return _combine(s_rgb[rows], term.cluster[rows], hi)

"""Fit results: per-texel Lafortune parameter maps, selection maps, residual.

A fit is a folder::

    FIT/
      params.zarr   zarr 3 group: rho_d (R, C, 3), rho_s (R, C, 3),
                    lobe_c (R, C, K, 3), lobe_n (R, C, K), rmse (R, C),
                    rel_rmse (R, C); the per-texel maps n_lobes (int8),
                    isotropic (uint8), status (int8), criterion, n_valid;
                    the residual residual_h (k, V, L) and residual_s
                    (R, C, 3, k) when k > 0, with the direction tables
                    view_dirs (V, 3) and light_dirs (L, 3) it is over; attrs: format, version, model,
                    n_lobes, residual_rank, cos_included, pitch_m,
                    working_space, mode, solver, criterion, options, source,
                    summary
      params.exr    the same maps as a multi-part OpenEXR (float): parts
                    "diffuse" (R,G,B), "specular" (R,G,B), "lobe<j>"
                    (Cx,Cy,Cz,n), "error" (rmse, rel_rmse), "model"
                    (n_lobes, isotropic, status; criterion when a selection
                    ran), "residual<i>"
                    (R,G,B of s_i) and "residual_basis" (h<i>, a V × L image)
                    A tabulated basis (the whole BTF of a factorized or local
                    fit, the basis of a hybrid; :mod:`btfkit.reflectance.basis`)
                    is stored as basis_transform (3, 3), basis_cluster (R, C),
                    basis_h<g> (clusters, k_g, V, L), basis_s<g> (R, C, n_g,
                    k_g) with view_dirs, light_dirs and attrs.basis_groups;
                    readers also fill residual_h/residual_s with its RGB form
                    when it has one cluster.  attrs.model is "lafortune",
                    "hybrid", "factorized" or "local".
      tiles/        per-tile results of a run, kept so a rerun resumes
      report.md     what was fitted and chosen, with figures (PNG)

The zarr group is the source of truth; the EXR is for other tools.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from typing import Any

import numpy as np
import zarr

from ..errors import DataError, FormatError
from ..reflectance import LafortuneParams
from ..reflectance.basis import BasisTerm, basis_term
from .atomic import atomic_directory
from .chunks import CheckedArray, open_group_array, open_store
from .exr import write_exr_parts

__all__ = ["FIT_FORMAT", "FIT_VERSION", "MAP_DTYPES", "FitResult", "write_fit", "read_fit"]

FIT_FORMAT = "btfkit-fit"
FIT_VERSION = 1

#: per-texel maps beside the parameters, with their stored dtypes
MAP_DTYPES = {"n_lobes": "int8", "isotropic": "uint8", "status": "int8", "criterion": "float32", "n_valid": "int32"}


@dataclass
class FitResult:
    """params: texel shape (rows, cols); rmse, rel_rmse (rows, cols); attrs;
    maps: name → (rows, cols) array (see ``MAP_DTYPES``); residual_h
    (k, V, L) and residual_s (rows, cols, C, k), or None without residual."""

    params: LafortuneParams  # texel shape (rows, cols)
    rmse: np.ndarray
    rel_rmse: np.ndarray
    attrs: dict
    maps: dict = field(default_factory=dict)
    residual_h: np.ndarray | None = None
    residual_s: np.ndarray | None = None
    # the directions residual_h is tabulated over, seen from the sample as a
    # whole (unit vectors): views (V, 3), lights (L, 3); stored with the
    # residual so that a viewer needs no cube
    view_dirs: np.ndarray | None = None
    light_dirs: np.ndarray | None = None
    #: the tabulated basis in its stored form (groups, transform, clusters);
    #: with one cluster, residual_h/residual_s hold its RGB form
    basis: BasisTerm | None = None

    def __post_init__(self):
        if self.basis is not None and self.residual_h is None and self.basis.n_clusters == 1:
            s, h = self.basis.rgb_form()
            self.residual_s, self.residual_h = s, h[0]
            self.view_dirs, self.light_dirs = self.basis.view_dirs, self.basis.light_dirs
        elif (self.basis is None and self.residual_h is not None and self.view_dirs is not None
              and self.light_dirs is not None and np.shape(self.residual_h)[0]):
            self.basis = basis_term(self.residual_s, self.residual_h, self.view_dirs, self.light_dirs)

    @property
    def model(self) -> str:
        return str(self.attrs.get("model", "lafortune"))

    @property
    def pitch_m(self) -> float:
        return float(self.attrs["pitch_m"])

    @property
    def cos_included(self) -> bool:
        return bool(self.attrs["cos_included"])

    @property
    def residual_rank(self) -> int:
        if self.basis is not None:
            return self.basis.rank
        return 0 if self.residual_h is None else int(self.residual_h.shape[0])


def _exr_parts(result: FitResult) -> dict:
    p = result.params
    K = p.n_lobes
    parts = {
        "diffuse": {"R": p.rho_d[..., 0], "G": p.rho_d[..., 1], "B": p.rho_d[..., 2]},
        "specular": {"R": p.rho_s[..., 0], "G": p.rho_s[..., 1], "B": p.rho_s[..., 2]},
    }
    for j in range(K):
        parts[f"lobe{j}"] = {
            "Cx": p.lobe_c[..., j, 0],
            "Cy": p.lobe_c[..., j, 1],
            "Cz": p.lobe_c[..., j, 2],
            "n": p.lobe_n[..., j],
        }
    parts["error"] = {"rmse": result.rmse, "rel_rmse": result.rel_rmse}
    model = {k: result.maps[k] for k in ("n_lobes", "isotropic", "status", "criterion") if k in result.maps}
    if "criterion" in model and not np.isfinite(model["criterion"]).any():
        del model["criterion"]  # no selection ran: no criterion to show (NaN everywhere)
    if model:
        parts["model"] = model
    if result.basis is not None and result.basis.n_clusters > 1:
        s, h = result.basis.rgb_form()
        parts["cluster"] = {"cluster": result.basis.cluster.astype(np.float32)}
        for i in range(s.shape[-1]):
            parts[f"residual{i}"] = {"R": s[..., 0, i], "G": s[..., 1, i], "B": s[..., 2, i]}
        parts["residual_basis"] = {f"c{c}h{i}": h[c, i] for c in range(h.shape[0]) for i in range(h.shape[1])}
    elif result.residual_rank:
        rs, rh = result.residual_s, result.residual_h
        assert rs is not None and rh is not None, "a residual of rank > 0 has both factors"
        for i in range(result.residual_rank):
            parts[f"residual{i}"] = {"R": rs[..., 0, i], "G": rs[..., 1, i], "B": rs[..., 2, i]}
        parts["residual_basis"] = {f"h{i}": rh[i] for i in range(result.residual_rank)}
    return parts


def write_fit(path, result: FitResult) -> None:
    """Write ``FIT/params.zarr`` and ``FIT/params.exr`` atomically.

    Parameters
    ----------
    path : path
        The fit folder (made if missing).
    result : FitResult
    """
    path = Path(path)
    p = result.params
    R, C = p.rho_d.shape[:2]
    K = p.n_lobes
    attrs = {"format": FIT_FORMAT, "version": FIT_VERSION, "model": "lafortune", "n_lobes": K,
             **result.attrs, "residual_rank": result.residual_rank}
    arrays = [
        ("rho_d", p.rho_d, "float32"),
        ("rho_s", p.rho_s, "float32"),
        ("lobe_c", np.asarray(p.lobe_c).reshape(R, C, K, 3), "float32"),
        ("lobe_n", np.asarray(p.lobe_n).reshape(R, C, K), "float32"),
        ("rmse", result.rmse, "float32"),
        ("rel_rmse", result.rel_rmse, "float32"),
    ]
    arrays += [(k, result.maps[k], MAP_DTYPES[k]) for k in MAP_DTYPES if k in result.maps]
    b = result.basis
    if b is not None:
        attrs["basis_groups"] = [list(g) for g in b.groups]
        arrays += [("basis_transform", b.transform, "float64"), ("basis_cluster", b.cluster, "int32"),
                   ("view_dirs", b.view_dirs, "float32"), ("light_dirs", b.light_dirs, "float32")]
        for i, (h, s) in enumerate(zip(b.h, b.s)):
            arrays += [(f"basis_h{i}", h, "float32"), (f"basis_s{i}", s, "float32")]
    elif result.residual_rank:
        h, s = result.residual_h, result.residual_s
        assert h is not None and s is not None, "a residual of rank > 0 has both factors"
        arrays += [("residual_h", h, "float32"), ("residual_s", s, "float32")]
        k, V, L = np.shape(h)
        for name, dirs, n in (("view_dirs", result.view_dirs, V), ("light_dirs", result.light_dirs, L)):
            if dirs is not None:
                if np.shape(dirs) != (n, 3):
                    raise FormatError(f"{path}: {name} is {np.shape(dirs)}, the residual needs ({n}, 3)")
                arrays.append((name, dirs, "float32"))
    path.mkdir(parents=True, exist_ok=True)
    with atomic_directory(path / "params.zarr") as tmp:
        store = open_store(tmp, writing=True)  # records every chunk it stores
        g = zarr.open_group(store=store, mode="w", zarr_format=3)
        g.attrs.update(attrs)
        for name, arr, dtype in arrays:
            arr = np.asarray(arr, dtype=dtype)
            a = g.create_array(name, shape=arr.shape, chunks=tuple(max(1, n) for n in arr.shape), dtype=dtype)
            if arr.size:
                a[...] = arr
        store.write_records(g)
    summary = result.attrs.get("summary", {})
    header = {
        "btfkit_model": str(attrs["model"]),
        "btfkit_n_lobes": K,
        "btfkit_pitch_m": float(result.attrs.get("pitch_m", 0.0)),
        "btfkit_residual_rank": result.residual_rank,
    }
    for key in ("mode", "criterion"):
        if key in result.attrs:
            header[f"btfkit_{key}"] = str(result.attrs[key])
    if "median_rel_rmse" in summary:
        header["btfkit_median_rel_rmse"] = float(summary["median_rel_rmse"])
    write_exr_parts(path / "params.exr", _exr_parts(result), precision="float", attributes=header)


def _check_attrs(where, attrs: dict) -> None:
    """The attributes readers use, with their types (before anything reads them)."""
    if "cos_included" not in attrs or not isinstance(attrs["cos_included"], bool):
        raise FormatError(f"{where}: attrs.cos_included is {attrs.get('cos_included', 'missing')!r}, expected true or false")
    pitch = attrs.get("pitch_m")
    if isinstance(pitch, bool) or not isinstance(pitch, (int, float)) or not np.isfinite(pitch) or pitch < 0:
        raise FormatError(f"{where}: attrs.pitch_m is {attrs.get('pitch_m', 'missing')!r}, expected a finite length ≥ 0 in metres")
    for key, kind, what in (("model", str, "a representation name"), ("working_space", str, "a colour space name"),
                            ("mode", str, "a fit mode"), ("summary", dict, "a mapping"), ("source", str, "a path")):
        if key in attrs and not isinstance(attrs[key], kind):
            raise FormatError(f"{where}: attrs.{key} is {attrs[key]!r}, expected {what}")
    for key in ("n_lobes", "residual_rank"):
        v = attrs.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise FormatError(f"{where}: attrs.{key} is {v!r}, expected a count ≥ 0")


class _FitArrays:
    """The checked arrays of one opened ``params.zarr`` group."""

    def __init__(self, zpath: Path, group, store, names: set):
        self.zpath, self.group, self.store, self.names = zpath, group, store, names

    def array(self, name, dtype, ndim):
        return open_group_array(self.zpath, self.group, self.store, self.names, name, dtype, ndim)

    def shaped(self, name, dtype, shape):
        a = self.array(name, dtype, len(shape))
        if tuple(a.shape) != tuple(shape):
            raise FormatError(f"{self.zpath}/{name}: shape {tuple(a.shape)}, expected {tuple(shape)}")
        return a

    def read(self, a, name, dtype=np.float64):
        return np.asarray(CheckedArray(a, self.zpath / name)[...], dtype=dtype)

    def basis(self, groups, R: int, C: int, rank: int) -> BasisTerm:
        """The tabulated basis of ``attrs.basis_groups`` (shapes, its rank, finite values checked)."""
        zpath = self.zpath
        if not isinstance(groups, list) or not all(isinstance(x, list) for x in groups):
            raise FormatError(f"{zpath}: attrs.basis_groups is {groups!r}, expected a list of channel lists")
        vdir, ldir = self.array("view_dirs", "float32", 2), self.array("light_dirs", "float32", 2)
        V, L = vdir.shape[0], ldir.shape[0]
        parts = {"basis_transform": self.array("basis_transform", "float64", 2),
                 "basis_cluster": self.shaped("basis_cluster", "int32", (R, C))}
        for i in range(len(groups)):
            hi, si = self.array(f"basis_h{i}", "float32", 4), self.array(f"basis_s{i}", "float32", 4)
            if tuple(hi.shape[2:]) != (V, L) or tuple(si.shape[:2]) != (R, C):
                raise FormatError(f"{zpath}: basis_h{i} {tuple(hi.shape)} / basis_s{i} {tuple(si.shape)} do not match "
                                  f"({V}, {L}) directions and ({R}, {C}) texels")
            parts[f"basis_h{i}"], parts[f"basis_s{i}"] = hi, si
        read = self.read
        try:
            basis = BasisTerm(read(parts["basis_transform"], "basis_transform"), tuple(groups),
                              tuple(read(parts[f"basis_h{i}"], f"basis_h{i}") for i in range(len(groups))),
                              tuple(read(parts[f"basis_s{i}"], f"basis_s{i}") for i in range(len(groups))),
                              read(parts["basis_cluster"], "basis_cluster", np.int32),
                              read(vdir, "view_dirs"), read(ldir, "light_dirs"))
        except DataError as e:
            raise FormatError(f"{zpath}: {e}") from None
        if basis.rank != rank:
            raise FormatError(f"{zpath}: attrs.residual_rank is {rank}, the stored basis has {basis.rank}")
        for name, a in (("basis_h", basis.h), ("basis_s", basis.s)):
            for i, x in enumerate(a):
                if not np.isfinite(x).all():
                    raise FormatError(f"{zpath}: {name}{i} holds non-finite values")
        return basis

    def residual(self, R: int, C: int, CH: int, rank: int):
        """The rank-``rank`` residual: ``h``, ``s`` and the direction tables (None where not stored)."""
        _, V, L = self.array("residual_h", "float32", 3).shape
        h = self.read(self.shaped("residual_h", "float32", (rank, V, L)), "residual_h")
        s = self.read(self.shaped("residual_s", "float32", (R, C, CH, rank)), "residual_s")
        vd = self.read(self.shaped("view_dirs", "float32", (V, 3)), "view_dirs") if "view_dirs" in self.names else None
        ld = self.read(self.shaped("light_dirs", "float32", (L, 3)), "light_dirs") if "light_dirs" in self.names \
            else None
        return h, s, vd, ld


def read_fit(path) -> FitResult:
    """Read a fit folder's ``params.zarr``; maps and residual when stored.

    Before anything is used: ``format`` and ``version``; every array's
    presence, dtype and shape; the attributes readers use; every recorded
    chunk present (see :mod:`btfkit.store.chunks`), each chunk's bytes
    checked as it is read.

    Parameters
    ----------
    path : path
        The fit folder (holding ``params.zarr``).

    Returns
    -------
    FitResult
        The parameters, error maps, attributes, selection maps and the
        residual or tabulated basis when the fit has one.

    Raises
    ------
    FormatError
        For anything that is not a readable fit of this version.
    """
    path = Path(path)
    zpath = path / "params.zarr"
    if not zpath.exists():
        raise FormatError(f"{path}: not a fit (no params.zarr inside)")
    store = open_store(zpath)
    try:
        g = zarr.open_group(store=store, mode="r")
        attrs: dict[str, Any] = dict(g.attrs)
        names = set(g.array_keys())
    except Exception as e:
        raise FormatError(f"{zpath}: not a zarr group ({e.__class__.__name__}: {e})") from None
    if attrs.get("format") != FIT_FORMAT:
        raise FormatError(f"{zpath}: attrs.format is {attrs.get('format')!r}, expected {FIT_FORMAT!r}")
    if attrs.get("version") != FIT_VERSION:
        raise FormatError(f"{zpath}: fit version {attrs.get('version')!r} is not supported (expected {FIT_VERSION})")
    _check_attrs(zpath, attrs)
    z = _FitArrays(zpath, g, store, names)
    rho_d = z.array("rho_d", "float32", 3)
    R, C, CH = rho_d.shape
    K = z.array("lobe_c", "float32", 4).shape[2]
    expect = {"rho_d": (R, C, CH), "rho_s": (R, C, CH), "lobe_c": (R, C, K, 3), "lobe_n": (R, C, K),
              "rmse": (R, C), "rel_rmse": (R, C)}
    arrs = {k: z.read(z.shaped(k, "float32", shape), k) for k, shape in expect.items()}
    maps = {k: z.read(z.shaped(k, dt, (R, C)), k, dt) for k, dt in MAP_DTYPES.items() if k in names}
    rank = int(attrs.get("residual_rank", 0))
    h = s = vd = ld = basis = None
    if "basis_groups" in attrs:
        basis = z.basis(attrs["basis_groups"], R, C, rank)
    elif rank:
        h, s, vd, ld = z.residual(R, C, CH, rank)
    params = LafortuneParams(arrs["rho_d"], arrs["rho_s"], arrs["lobe_c"], arrs["lobe_n"])
    return FitResult(params, arrs["rmse"], arrs["rel_rmse"], attrs, maps, h, s, vd, ld, basis)

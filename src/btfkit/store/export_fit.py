"""A factorized fit as the matrices of a Bonn DFMF file (colour model 0).

A ``factorized`` fit is one tabulated basis for the whole BTF
(:mod:`btfkit.reflectance.basis`): in its RGB form, channel c at texel
(row, col) and directions (view, light) is

    rgb_c = Σ_k s_rgb[row, col, c, k] · h[0, k, view, light],

which is the DFMF product Σ_k U[lv, k]·SxV[xy, k] with U = h[0] as
(nV·nL, K), row lv = view·nL + light, and SxV = s_rgb[..., c, :] as
(W·H, K), row xy = row·W + col (W = cols; the layout of
docs/import.md, which the UBO2014 reader decodes without flips).  The RGB
form is exact for any colour transform, so colour model 0 (RGB as stored)
serves every fit; per channel, components whose coefficients are all zero
in that channel are left out.  S (the singular values) are ones: SxV
carries the scale.

This module only builds and checks the matrices (store imports no stage);
the bytes are written by
:func:`btfkit.processing.formats.ubo2014_write.export_fit_ubo2014`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..errors import DataError, FormatError
from ..geometry import vector_to_spherical
from .fit import FitResult, read_fit

__all__ = ["SCALARS", "DfmfFactors", "load_fit", "dfmf_factors"]

#: --scalar name → (bytes per scalar, numpy dtype)
SCALARS: dict[str, tuple[int, np.dtype]] = {"half": (2, np.dtype("<f2")), "float": (4, np.dtype("<f4"))}
CHANNELS = ("R", "G", "B")


@dataclass
class DfmfFactors:
    """What a DFMF file of the fit holds: per channel U (nV·nL, k_c) and SxV
    (W·H, k_c), already in the stored dtype; the sampling in radians; the
    header fields (keywords of ``ubo2014_write.encode_header``)."""

    U: list
    SxV: list
    views_rad: np.ndarray  # (nV, 2) θ, φ
    lights_rad: np.ndarray  # (nL, 2)
    width: int
    height: int
    scalar_size: int
    header: dict


def load_fit(fit) -> tuple[FitResult, str]:
    """A fit and the name to put in messages, from a fit folder or a FitResult.

    Parameters
    ----------
    fit : path or FitResult

    Returns
    -------
    (FitResult, str)
    """
    if isinstance(fit, FitResult):
        return fit, "fit"
    path = Path(fit)
    if not path.is_dir():
        raise FormatError(f"{path}: no such fit folder")
    return read_fit(path), str(path)


def _stored(a: np.ndarray, dtype: np.dtype, what: str, index_names, name: str, scalar: str) -> np.ndarray:
    """``a`` cast to ``dtype``; DataError naming the first entry that does not fit."""
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"{name}: {what} at {_where(index_names, idx)} is {a[idx]!r} (not finite)")
    with np.errstate(over="ignore"):
        out = a.astype(dtype)
    bad = ~np.isfinite(out)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        hint = "; export with --scalar float" if scalar == "half" else ""
        raise DataError(f"{name}: {what} at {_where(index_names, idx)} is {a[idx]:.7g}, beyond the {scalar} range "
                        f"(±{float(np.finfo(dtype).max):g}){hint}")
    return out


def _where(index_names, idx) -> str:
    return ", ".join(f"{n} {i}" for n, i in zip(index_names, idx))


def _check_representable(fit: FitResult, name: str) -> None:
    model = fit.model
    p = fit.params
    if model in ("lafortune", "hybrid") or p.n_lobes > 0:
        raise DataError(f"{name}: model {model!r} with {p.n_lobes} Lafortune lobe(s) cannot be written as DFMF; "
                        "only factorized fits (one basis for the whole BTF) export to UBO2014")
    b = fit.basis
    if model == "local" or (b is not None and b.n_clusters > 1):
        n = 1 if b is None else b.n_clusters
        raise DataError(f"{name}: model {model!r} has {n} texel clusters with a basis each; DFMF holds one basis "
                        "per channel, so only single-cluster factorized fits export to UBO2014")
    if model != "factorized":
        raise DataError(f"{name}: model {model!r} is not 'factorized'; only factorized fits export to UBO2014")
    if b is None or b.rank == 0:
        raise DataError(f"{name}: a factorized fit without a stored basis (rank 0); nothing to export")
    for field in ("rho_d", "rho_s"):
        a = np.asarray(getattr(p, field))
        nz = np.argwhere(a != 0)
        if nz.size:
            r, c = (int(x) for x in nz[0][:2])
            raise DataError(f"{name}: model 'factorized' but {field} is non-zero (texel row {r}, col {c}); "
                            "a DFMF file holds the basis only, so the fit is not representable")


def _angles(dirs: np.ndarray, what: str, name: str) -> np.ndarray:
    th, ph = vector_to_spherical(dirs)
    bad = np.flatnonzero(~(th <= math.pi / 2))
    if bad.size:
        k = int(bad[0])
        raise DataError(f"{name}: {what} {k} {tuple(float(x) for x in dirs[k])} is below the sample plane; "
                        "DFMF directions lie on the upper hemisphere")
    return np.stack([th, ph], -1)


def dfmf_factors(fit, *, scalar: str = "half") -> DfmfFactors:
    """The DFMF matrices of a single-cluster factorized fit, in ``scalar``.

    Parameters
    ----------
    fit : path or FitResult
    scalar : {"half", "float"}
        The stored scalar.

    Returns
    -------
    DfmfFactors

    Raises
    ------
    DataError, FormatError
        Naming the fit and what is wrong: lobes, clusters, non-zero
        diffuse/specular terms, directions below the horizon, and values the
        scalar cannot hold (the array, channel and index).
    """
    if scalar not in SCALARS:
        raise DataError(f"scalar must be one of {', '.join(SCALARS)}, not {scalar!r}")
    size, dtype = SCALARS[scalar]
    fit, name = load_fit(fit)
    _check_representable(fit, name)
    if "cos_included" not in fit.attrs:
        raise DataError(f"{name}: attrs.cos_included is missing (the DFMF cosine flag needs it)")
    b = fit.basis
    s_rgb, h = b.rgb_form()  # (R, C, 3, K), (1, K, V, L)
    R, C, _, K = s_rgb.shape
    V, L = len(b.view_dirs), len(b.light_dirs)
    u_all = np.ascontiguousarray(np.moveaxis(h[0], 0, -1).reshape(V * L, K))  # row v·L + l
    u_st = _stored(u_all, dtype, "basis U", ("row view·nL+light", "component"), name, scalar)
    U, SxV = [], []
    for c, ch in enumerate(CHANNELS):
        sxv = s_rgb[:, :, c, :].reshape(R * C, K)  # row r·C + col
        keep = np.flatnonzero(np.any(sxv != 0, axis=0))
        keep = keep if keep.size else np.array([0])
        s_st = _stored(s_rgb[:, :, c, :], dtype, f"coefficient SxV (channel {ch})", ("texel row", "col", "component"),
                       name, scalar)
        U.append(np.ascontiguousarray(u_st[:, keep]))
        SxV.append(np.ascontiguousarray(s_st.reshape(R * C, K)[:, keep]))
    pitch = fit.attrs.get("pitch_m")
    ppmm = 1e-3 / float(pitch) if isinstance(pitch, (int, float)) and math.isfinite(pitch) and pitch > 0 else 0.0
    xml = (f"<btfkit export={quoteattr('fit')} model={quoteattr(fit.model)} rank={quoteattr(str(K))} "
           f"working_space={quoteattr(str(fit.attrs.get('working_space', 'sRGB')))} "
           f"source={quoteattr(str(fit.attrs.get('source', name)))}/>")
    header = {"cosine_flag": int(bool(fit.attrs["cos_included"])), "pixels_per_mm": ppmm,
              "channel_names": CHANNELS, "xml": xml, "measurement_setup": "btfkit factorized fit",
              "rgb_scale": (1.0, 1.0, 1.0)}
    return DfmfFactors(U, SxV, _angles(b.view_dirs, "view direction", name),
                       _angles(b.light_dirs, "light direction", name), C, R, size, header)

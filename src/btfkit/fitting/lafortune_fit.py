"""Per-texel fit of Lafortune lobes to BTF samples, by variable projection
(the problem itself, its starts and its local runs: :mod:`.problem`).

A texel at a time with nlopt; the tile solvers of :mod:`.batched` and
:mod:`.clustered` fit the same problem for many texels at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import FitError
from ..reflectance import LafortuneParams
from .options import DEFAULT_STARTS, FitOptions, FitStatus
from .problem import PreparedFit, fit_prepared, n_parameters, prepare_samples

__all__ = [
    "DEFAULT_STARTS",
    "PreparedFit",
    "FitOptions",
    "FitStatus",
    "TexelFit",
    "fit_texel",
    "fit_texels",
    "n_parameters",
]


@dataclass
class TexelFit:
    """Result of :func:`fit_texel`.

    params: rho_d (C,), rho_s (C,), lobe_c (K, 3), lobe_n (K,), first lobe
    normalised (max|C| = 1); rmse: root mean square residual, unweighted,
    over the valid samples and all channels; n_valid: valid samples;
    n_evals: objective evaluations; status: :class:`FitStatus`.
    """

    params: LafortuneParams
    rmse: float
    n_valid: int
    n_evals: int
    status: FitStatus


def fit_texel(values, wi, wr, valid=None, options: FitOptions | None = None, weights=None) -> TexelFit:
    """Fit Lafortune lobes to one texel's samples.

    values (D, C) BTF values (any float dtype; computed in float64); wi, wr
    (D, 3) light and view directions in the sample frame; valid (D,) bool or
    None; weights (D,) or (D, C), e.g. inverse noise variances, or None.
    A sample is used when it is valid and its values, directions and
    weights are finite, with weights > 0.  With ``options.cos_included`` the
    model compared is ``btf_value`` = f_r·max(0, cos θ_i).

    With no valid sample, or no positive value, all ρ are 0.  With fewer
    valid samples than the unknowns of one channel (ρ_d, ρ_s and the lobe
    shape, see :func:`n_parameters`), only ρ_d is fitted (ρ_s = 0).  The lobe
    shape reported where ρ_s = 0 is the first start's.
    """
    options = options or FitOptions()
    y, w, a, p = prepare_samples(values, wi, wr, valid, weights, options.cos_included)
    n_ch = np.shape(values)[1]
    f = fit_prepared(y, w, a, p, n_ch, options)
    dt = np.dtype(options.dtype)
    params = LafortuneParams(f.rho_d, f.rho_s, f.lobe_c, f.lobe_n).astype(dt)
    return TexelFit(params, f.rmse, len(y), f.n_evals, f.status)


def fit_texels(
    values,
    wi,
    wr,
    valid=None,
    options: FitOptions | None = None,
    progress: Callable[[int], None] | None = None,
    weights=None,
    progress_every: int = 16,
):
    """Fit every texel of a tile independently with :func:`fit_texel`.

    values (T, D, C); wi, wr (T, D, 3) or (D, 3) shared by all texels;
    valid (T, D) or None; weights (T, D) or (T, D, C) or None.  ``progress``
    is called with the number of texels done every ``progress_every`` texels
    and at the end.

    Returns (params with texel shape (T,), rmse (T,), info) where info holds
    ``status`` (T,) int8 (:class:`FitStatus`), ``n_valid`` (T,) and
    ``n_evals`` (T,).
    """
    options = options or FitOptions()
    values = np.asarray(values)
    if values.ndim != 3:
        raise FitError(f"values: expected shape (T, D, C), got {values.shape}")
    t, d, n_ch = values.shape
    wi, wr = np.asarray(wi), np.asarray(wr)
    for name, arr in (("wi", wi), ("wr", wr)):
        if arr.shape not in ((d, 3), (t, d, 3)):
            raise FitError(f"{name}: expected shape ({d}, 3) or ({t}, {d}, 3), got {arr.shape}")
    if valid is not None and np.shape(valid) != (t, d):
        raise FitError(f"valid: expected shape ({t}, {d}), got {np.shape(valid)}")
    if weights is not None and np.shape(weights)[:2] != (t, d):
        raise FitError(f"weights: expected shape ({t}, {d}) or ({t}, {d}, {n_ch}), got {np.shape(weights)}")
    k = options.n_lobes
    dt = np.dtype(options.dtype)
    rho_d = np.zeros((t, n_ch), dt)
    rho_s = np.zeros((t, n_ch), dt)
    lobe_c = np.zeros((t, k, 3), dt)
    lobe_n = np.zeros((t, k), dt)
    rmse = np.zeros(t, dt)
    info = {
        "status": np.zeros(t, np.int8),
        "n_valid": np.zeros(t, np.int32),
        "n_evals": np.zeros(t, np.int32),
    }
    for i in range(t):
        fit = fit_texel(
            values[i],
            wi if wi.ndim == 2 else wi[i],
            wr if wr.ndim == 2 else wr[i],
            None if valid is None else valid[i],
            options,
            None if weights is None else weights[i],
        )
        rho_d[i], rho_s[i] = fit.params.rho_d, fit.params.rho_s
        lobe_c[i], lobe_n[i] = fit.params.lobe_c, fit.params.lobe_n
        rmse[i] = fit.rmse
        info["status"][i] = fit.status
        info["n_valid"][i] = fit.n_valid
        info["n_evals"][i] = fit.n_evals
        if progress is not None and ((i + 1) % progress_every == 0 or i + 1 == t):
            progress(i + 1)
    return LafortuneParams(rho_d, rho_s, lobe_c, lobe_n), rmse, info

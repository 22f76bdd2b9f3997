"""Merge exposure brackets into one linear image in DN per second.

For bracket k with exposure t_k the measured value D_k (DN above black) has
mean X·t_k and, under a shot + read noise model with gain g (e⁻/DN) and read
noise σ_r (DN), variance Var(D_k) = X·t_k/g + σ_r².  The minimum-variance
unbiased combination of the unsaturated estimates D_k/t_k weights each by
the inverse of its variance, w_k = t_k² / Var(D_k) (e.g. Granados et al.,
"Optimal HDR reconstruction with linear digital cameras", CVPR 2010).  The
variance is evaluated at a pilot estimate of X (from the longest unsaturated
exposure), not at each noisy D_k, so the weights do not correlate with the
noise and the merge stays unbiased.  With no noise model (g, σ_r unknown)
the weights reduce to w_k ∝ t_k, optimal for shot-noise-limited data.
"""

from __future__ import annotations

import numpy as np

__all__ = ["merge_exposures"]


def merge_exposures(
    images,
    saturated,
    exposures_s,
    *,
    gain_e_per_dn: float | None = None,
    read_noise_dn: float = 0.0,
):
    """Merge brackets.

    images: sequence of (H, W, C) float arrays, DN above black;
    saturated: sequence of (H, W) bool masks (True = unusable);
    exposures_s: exposure time of each.
    Returns (rate (H, W, C) float32 in DN/s, all_saturated (H, W) bool,
    used (H, W) uint8 = number of brackets that contributed).
    Pixels where every bracket is saturated get the shortest exposure's
    (clipped, lower-bound) value and are flagged.  NaN/inf inputs are
    treated as unusable for that bracket.
    """
    t = np.asarray(exposures_s, dtype=np.float64)
    if len(images) != len(t) or len(saturated) != len(t) or len(t) == 0:
        raise ValueError("need one saturation mask and one exposure per image")
    if np.any(~(t > 0)):
        raise ValueError("exposure times must be > 0")
    order = np.argsort(-t)  # longest first
    imgs = [np.asarray(images[i], dtype=np.float64) for i in order]
    sats = [np.asarray(saturated[i], dtype=bool) for i in order]
    t = t[order]
    H, W, C = imgs[0].shape
    usable = [~s & np.all(np.isfinite(im), axis=-1) for im, s in zip(imgs, sats)]

    # pilot estimate: the longest usable exposure
    pilot = np.zeros((H, W, C))
    have = np.zeros((H, W), dtype=bool)
    for im, ok, tk in zip(imgs, usable, t):
        take = ok & ~have
        pilot[take] = im[take] / tk
        have |= take
    pilot = np.maximum(pilot, 0.0)

    num = np.zeros((H, W, C))
    den = np.zeros((H, W, C))
    used = np.zeros((H, W), dtype=np.uint8)
    for im, ok, tk in zip(imgs, usable, t):
        if gain_e_per_dn is None:
            w = np.full((H, W, C), tk)
        else:
            var = pilot * tk / gain_e_per_dn + read_noise_dn**2
            w = tk**2 / np.maximum(var, 1e-12)
        w = np.where(ok[..., None], w, 0.0)
        num += w * np.where(ok[..., None], im / tk, 0.0)
        den += w
        used += ok
    rate = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    all_sat = used == 0
    if np.any(all_sat):
        shortest = np.nan_to_num(imgs[-1] / t[-1], nan=0.0, posinf=0.0, neginf=0.0)
        rate[all_sat] = shortest[all_sat]
    return rate.astype(np.float32), all_sat, used

"""Merge exposure brackets into one linear image in DN per second at a
reference gain.

Noise model (EMVA 1288 linear model, as in :mod:`btfkit.rig.sim.sensor`):
bracket k with exposure t_k and analogue gain a_k relative to the reference
(ISO_k / ISO_ref) measures D_k (DN above black) with mean a_k·X·t_k, X the
rate in DN/s at the reference gain, and variance a_k²·(X·t_k/g + σ_r²), with
g (e⁻/DN) and σ_r (DN) at the reference gain.  The estimate D_k/(a_k t_k)
then has variance (X t_k/g + σ_r²)/t_k², and the minimum-variance unbiased
combination weights each usable bracket by the inverse, w_k = t_k² / (X t_k/g
+ σ_r²) (Granados et al., "Optimal HDR reconstruction with linear digital
cameras", CVPR 2010).  X in the weights is a pilot estimate (the longest
usable exposure), not each noisy D_k, so the weights do not correlate with
the noise and the merge stays unbiased.  With no noise model (g unknown) the
weights reduce to w_k ∝ t_k, optimal for shot-noise-limited data.  The
merged variance is 1/Σ_k w_k (reported as ``variance``).

Per pixel, a bracket is unusable where it is saturated, clipped at the
ADC's floor (``black_clipped``) or not finite.  A pixel with no usable
bracket is flagged by why: ``saturated`` (value: the shortest exposure's,
a lower bound), else ``dark`` (the longest's, an upper bound), else
``invalid`` (0).

Exposure ratios.  EXIF times can be wrong (a shutter that does not meet its
nominal time, a firmware that rounds), so each bracket's ratio to the next
longer one is estimated from the pixels usable in both with a signal of at
least ``min_signal_dn`` in the shorter and at most 0.8 × the longer's
largest usable value divided by the EXIF ratio: r = ΣD_long/ΣD_short (a ratio
estimator; standard error from its residuals e = D_long − r·D_short,
se = √Σe² / ΣD_short, Cochran, "Sampling Techniques", §6.4).  Where
|r/r_exif − 1| exceeds max(5·se/r, ``ratio_tolerance``), a warning names
the brackets and, with ``ratio_policy="estimate"``, the estimated ratio
replaces EXIF's (the longest exposure's time anchors the scale).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

__all__ = ["HdrResult", "ExposureRatioWarning", "merge_brackets", "estimate_exposure_ratio",
           "predicted_merge_variance"]


class ExposureRatioWarning(UserWarning):
    """An exposure ratio measured from the pixels disagrees with EXIF's."""


@dataclass
class HdrResult:
    """rate (H, W, C) float32 DN/s at the reference gain; variance (H, W, C)
    float32 of rate (inf where unknown; from the noise model, or None without
    one); saturated / dark / invalid (H, W) bool: no usable bracket, and why;
    used (H, W) uint8 brackets that contributed; exposures_s the times used
    (EXIF's, or corrected); ratios [(r_exif, r_est, se, n_pixels, replaced)]
    of each bracket to the next longer one, longest first."""

    rate: np.ndarray
    variance: np.ndarray | None
    saturated: np.ndarray
    dark: np.ndarray
    invalid: np.ndarray
    used: np.ndarray
    exposures_s: np.ndarray
    ratios: list = field(default_factory=list)


def estimate_exposure_ratio(long_img, short_img, ok, min_signal_dn: float, max_short_dn: float = np.inf):
    """(r, se, n) of D_long/D_short over the values of pixels ``ok`` (H, W)
    whose short signal lies in [min_signal_dn, max_short_dn]; (nan, nan, n)
    when fewer than 100 values qualify.  Selecting on the short bracket, far
    from the long one's white level, keeps the long values untruncated."""
    a = np.asarray(long_img, dtype=np.float64)[ok]
    b = np.asarray(short_img, dtype=np.float64)[ok]
    sel = (b >= min_signal_dn) & (b <= max_short_dn)
    a, b = a[sel], b[sel]
    n = int(a.size)
    if n < 100 or b.sum() <= 0:
        return float("nan"), float("nan"), n
    r = a.sum() / b.sum()
    se = np.sqrt(np.sum((a - r * b) ** 2)) / b.sum()
    return float(r), float(se), n


def predicted_merge_variance(rate, exposures_s, gain_e_per_dn, read_noise_dn):
    """1/Σ_k t_k²/(X t_k/g + σ_r²): the variance of the merged rate X (DN/s)
    when every bracket is usable."""
    t = np.asarray(exposures_s, dtype=np.float64)
    x = np.asarray(rate, dtype=np.float64)[..., None]
    return 1.0 / np.sum(t**2 / (x * t / gain_e_per_dn + read_noise_dn**2), axis=-1)


def merge_brackets(
    images,
    saturated,
    exposures_s,
    *,
    gain_e_per_dn: float | None = None,
    read_noise_dn: float = 0.0,
    black_clipped=None,
    relative_gain=None,
    ratio_policy: str = "estimate",
    ratio_tolerance: float = 0.01,
    min_signal_dn: float | None = None,
    names=None,
) -> HdrResult:
    """Merge brackets (see the module docstring).

    images: sequence of (H, W, C) DN above black; saturated, black_clipped:
    sequences of (H, W) bool (True = unusable); exposures_s: EXIF times;
    relative_gain: a_k per bracket (default 1); ratio_policy: "estimate"
    (warn and use the measured ratio where it disagrees), "warn" (warn,
    keep EXIF) or "exif" (no check); names: bracket names for the warnings.
    """
    t_exif = np.asarray(exposures_s, dtype=np.float64)
    K = len(t_exif)
    if K == 0 or len(images) != K or len(saturated) != K:
        raise ValueError("need one saturation mask and one exposure per image")
    if np.any(~(t_exif > 0)) or not np.all(np.isfinite(t_exif)):
        raise ValueError("exposure times must be finite and > 0")
    if ratio_policy not in ("estimate", "warn", "exif"):
        raise ValueError(f"ratio_policy {ratio_policy!r} is not 'estimate', 'warn' or 'exif'")
    br = _Brackets.longest_first(images, saturated, black_clipped, t_exif, relative_gain, names)
    ratios = []
    if ratio_policy != "exif":
        floor = min_signal_dn if min_signal_dn is not None else max(50.0 * read_noise_dn, 20.0)
        ratios = br.check_ratios(floor, ratio_tolerance, replace=ratio_policy == "estimate")
    rate, variance, used = br.weighted_merge(gain_e_per_dn, read_noise_dn)
    sat_px, dark_px, invalid_px = br.fill_unmerged(rate, used == 0)
    t_out = np.empty(K)
    t_out[br.order] = br.t
    return HdrResult(rate.astype(np.float32), variance, sat_px, dark_px, invalid_px, used, t_out, ratios)


@dataclass
class _Brackets:
    """The brackets of one merge, longest exposure first, with what is usable in each."""

    order: np.ndarray  # input index of each bracket here
    imgs: list  # (H, W, C) DN above black
    sats: list  # (H, W) saturated
    lows: list  # (H, W) clipped at black
    finite: list  # (H, W) all channels finite
    t: np.ndarray  # exposure times (EXIF; measured ratios may replace them)
    a: np.ndarray  # relative gain per bracket
    label: list  # names for the warnings

    @classmethod
    def longest_first(cls, images, saturated, black_clipped, t_exif, relative_gain, names) -> "_Brackets":
        K = len(t_exif)
        a = np.ones(K) if relative_gain is None else np.asarray(relative_gain, dtype=np.float64)
        order = np.argsort(-t_exif, kind="stable")  # longest first
        imgs = [np.asarray(images[i], dtype=np.float64) for i in order]
        H, W, _C = imgs[0].shape
        clipped = black_clipped if black_clipped is not None else [np.zeros((H, W), bool)] * K
        return cls(order, imgs, [np.asarray(saturated[i], dtype=bool) for i in order],
                   [np.asarray(clipped[i], dtype=bool) for i in order],
                   [np.all(np.isfinite(im), axis=-1) for im in imgs], t_exif[order].copy(), a[order],
                   [str(names[i]) if names is not None else f"bracket {i}" for i in order])

    @property
    def usable(self) -> list:
        return [f & ~s & ~lo for f, s, lo in zip(self.finite, self.sats, self.lows)]

    @property
    def scale(self) -> np.ndarray:
        return self.a * self.t  # DN per (DN/s at the reference gain)

    def check_ratios(self, floor: float, tolerance: float, *, replace: bool) -> list:
        """Each neighbouring pair's exposure ratio measured against EXIF's; a disagreement warns and,
        with ``replace``, the measured ratio sets the shorter bracket's time.  Returns
        (EXIF ratio, measured, its standard error, pixels, replaced) per pair."""
        usable, imgs, t, a = self.usable, self.imgs, self.t, self.a
        ratios = []
        for k in range(1, len(t)):
            r_exif = (a[k - 1] * t[k - 1]) / (a[k] * t[k])
            both = usable[k - 1] & usable[k]
            top = np.max(imgs[k - 1][usable[k - 1]]) if usable[k - 1].any() else 0.0
            # 0.8: stay clear of the long bracket's white level even if EXIF is off by 20 %
            r, se, n = estimate_exposure_ratio(imgs[k - 1], imgs[k], both, floor, 0.8 * top / r_exif)
            replaced = False
            if np.isfinite(r) and abs(r / r_exif - 1) > max(5 * se / r, tolerance):
                what = "using the measured ratio" if replace else "keeping EXIF's"
                warnings.warn(
                    f"{self.label[k - 1]} / {self.label[k]}: exposure ratio measured from {n} pixel values is "
                    f"{r:.4g} ± {se:.2g}, EXIF says {r_exif:.4g} ({100 * (r / r_exif - 1):+.1f} %); {what}",
                    ExposureRatioWarning, stacklevel=3,
                )
                if replace:
                    t[k] = a[k - 1] * t[k - 1] / (r * a[k])
                    replaced = True
            ratios.append((float(r_exif), r, se, n, replaced))
        return ratios

    def weighted_merge(self, gain_e_per_dn, read_noise_dn):
        """The inverse-variance weighted rate (weights from a pilot: the longest usable bracket of each
        pixel), its variance (None without a noise model), and how many brackets each pixel used."""
        imgs, usable, scale = self.imgs, self.usable, self.scale
        H, W, C = imgs[0].shape
        pilot = np.zeros((H, W, C))
        have = np.zeros((H, W), dtype=bool)
        for im, ok, sk in zip(imgs, usable, scale):
            take = ok & ~have
            pilot[take] = im[take] / sk
            have |= take
        pilot = np.maximum(pilot, 0.0)
        num = np.zeros((H, W, C))
        den = np.zeros((H, W, C))
        used = np.zeros((H, W), dtype=np.uint8)
        for im, ok, tk, sk in zip(imgs, usable, self.t, scale):
            if gain_e_per_dn is None:
                w = np.full((H, W, C), tk)
            else:
                w = tk**2 / np.maximum(pilot * tk / gain_e_per_dn + read_noise_dn**2, 1e-12)
            w = np.where(ok[..., None], w, 0.0)
            num += w * np.where(ok[..., None], im / sk, 0.0)
            den += w
            used += ok
        rate = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
        variance = None
        if gain_e_per_dn is not None:
            variance = np.where(den > 0, 1.0 / np.where(den > 0, den, 1.0), np.inf).astype(np.float32)
        return rate, variance, used

    def fill_unmerged(self, rate, none):
        """Pixels no bracket could give (``none``), filled in ``rate``: saturated everywhere → the
        shortest finite bracket (a lower bound); black everywhere → the longest; otherwise 0.
        Returns the three masks."""
        imgs, finite, scale = self.imgs, self.finite, self.scale
        any_sat = np.logical_or.reduce(self.sats)
        any_dark = np.logical_or.reduce([lo & f for lo, f in zip(self.lows, finite)])
        sat_px = none & any_sat
        dark_px = none & ~any_sat & any_dark
        invalid_px = none & ~sat_px & ~dark_px
        if sat_px.any():
            bound = next((im / sk for im, f, sk in zip(reversed(imgs), reversed(finite), reversed(scale))
                          if f[sat_px].all()), None)
            shortest = np.nan_to_num(imgs[-1] / scale[-1], nan=0.0, posinf=0.0, neginf=0.0) if bound is None else bound
            rate[sat_px] = shortest[sat_px]
        if dark_px.any():
            rate[dark_px] = np.nan_to_num(imgs[0] / scale[0], nan=0.0, posinf=0.0, neginf=0.0)[dark_px]
        rate[invalid_px] = 0.0
        return sat_px, dark_px, invalid_px

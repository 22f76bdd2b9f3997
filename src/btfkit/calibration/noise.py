"""Sensor noise from photon transfer (EMVA Standard 1288, Release 4.0 Linear).

Input: pairs of flat-field frames at several exposure times and pairs of
dark frames (lens capped), each frame as the half-size linear RGB of
:mod:`btfkit.processing.raw` (DN above black; a channel value is the mean
of ``photosites[c]`` photosites: 1 for R and B, 2 for the averaged greens
of a Bayer block).  Per channel and pair (EMVA 1288 §4.1 and §6.3):

    μ = mean((A + B)/2),   σ² = n · var(A − B)/2         (n photosites averaged)

over the pixels not saturated in either frame: the difference of two frames
removes every fixed pattern, so the flat need not be uniform.  A pair with
more than 0.1 % of its pixels saturated is left out of the fits.  Then

* **gain** K (DN per electron, §6.3): the slope of the photon transfer
  σ²_flat − σ²_dark = K · (μ_flat − μ_dark), a least-squares line through
  the origin over the pairs below 70 % of the saturation signal, its 1σ the
  larger of the residuals' and the one each pair's own sampling variance
  gives (2σ⁴/(N − 1) for N pixels);
* **read noise** σ_r (electrons, §6.4): the dark variance as a line over
  the exposure time, σ²_dark(t) = K²·(σ_r² + μ_I·t) + 1/12 (quantisation),
  so σ_r = √(σ²_dark(0) − 1/12)/K from its intercept (1σ likewise);
* **dark current** μ_I (electrons per second, §8.1): the slope of the mean
  dark signal over the exposure time, divided by K;
* **linearity error** (§6.5): the flat signal μ_flat − μ_dark against the
  exposure time over the pairs between 5 % and 95 % of saturation, a
  least-squares line, and LE = (max δ − min δ)/2 of the relative deviations
  δ = (μ − fit)/fit, in percent.

The dark mean and variance at a flat pair's exposure come from these lines,
so dark pairs are needed at two exposure times at least (EMVA takes one at
every flat exposure; so does ``btfkit calibrate noise --sim``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import stats

from ..errors import DataError
from ..store.calibration import Calibration

__all__ = ["PairStatistics", "ChannelNoise", "NoiseCalibration", "pair_statistics", "photon_transfer",
           "BAYER_PHOTOSITES", "CHANNELS", "calibration_with_noise", "photon_transfer_figure"]

CHANNELS = ("R", "G", "B")
#: Photosites averaged into each channel of a 2×2 binned Bayer block.
BAYER_PHOTOSITES = (1, 2, 1)
_QUANTISATION_DN2 = 1.0 / 12.0  # a uniform rounding error of ±½ DN
_PTC_MAX = 0.70  # EMVA: the gain from the signals up to 70 % of saturation
_LINEARITY_RANGE = (0.05, 0.95)
#: A pair with more saturated pixels than this is near saturation: left out
#: of the fits (fewer are hot pixels, left out pixel by pixel).
_MAX_SATURATED = 1e-3


@dataclass
class PairStatistics:
    """Mean (3,) and temporal variance (3,) per photosite of one pair, DN and DN²."""

    exposure_s: float
    mean: np.ndarray
    variance: np.ndarray
    n_pixels: int
    saturated_fraction: float
    names: tuple[str, str] = ("", "")
    photosites: tuple[int, int, int] = BAYER_PHOTOSITES

    def variance_of_variance(self) -> np.ndarray:
        """Sampling variance (3,) of ``variance``: 2σ⁴/(N − 1) (Gaussian noise)."""
        return 2.0 * self.variance**2 / (self.n_pixels - 1)

    def variance_of_mean(self) -> np.ndarray:
        """Sampling variance (3,) of ``mean``: σ²/(2·n·N) (two frames, n photosites a value, N values)."""
        return self.variance / (2.0 * np.asarray(self.photosites, float) * self.n_pixels)


@dataclass
class ChannelNoise:
    gain_dn_per_e: float
    gain_sigma: float
    read_noise_e: float
    read_noise_sigma_e: float
    dark_current_e_per_s: float
    dark_current_sigma_e_per_s: float
    linearity_error_percent: float
    n_pairs_fit: int

    @property
    def gain_e_per_dn(self) -> float:
        return 1.0 / self.gain_dn_per_e

    @property
    def read_noise_dn(self) -> float:
        return self.read_noise_e * self.gain_dn_per_e


@dataclass
class NoiseCalibration:
    channels: dict[str, ChannelNoise]
    n_flat_pairs: int
    n_dark_pairs: int
    saturation_dn: np.ndarray
    flats: list[PairStatistics] = field(default_factory=list)
    darks: list[PairStatistics] = field(default_factory=list)

    def record(self) -> dict:
        """One camera's entry of the calibration file's ``noise`` section (:mod:`btfkit.store.calibration`)."""
        return {"n_flat_pairs": self.n_flat_pairs, "n_dark_pairs": self.n_dark_pairs,
                "channels": {c: {k: (float(v) if isinstance(v, float) else v) for k, v in asdict(r).items()}
                             for c, r in self.channels.items()}}


def calibration_with_noise(cal: Calibration, results: dict[str, NoiseCalibration], *, source: str) -> Calibration:
    """``cal`` with the ``noise`` section holding ``results`` {camera: …}
    (cameras measured before and not now are kept)."""
    import copy

    for cid in results:
        cal.camera(cid)  # a camera the calibration does not know: DataError
    new = copy.deepcopy(cal)
    cams = dict((cal.noise or {}).get("cameras", {}))
    cams.update({cid: r.record() for cid, r in results.items()})
    new.noise = {"source": source, "cameras": cams}
    return new


def pair_statistics(a, b, exposure_s: float, *, saturated=None, photosites=BAYER_PHOTOSITES,
                    names=("", "")) -> PairStatistics:
    """Mean and temporal variance per photosite (module docstring) of the
    frames ``a`` and ``b`` (H, W, 3) of one exposure; ``saturated`` (H, W)
    bool marks pixels saturated in either frame (left out)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise DataError(f"{names[0]}, {names[1]}: frames of one pair must both be (H, W, 3), got {a.shape} and {b.shape}")
    ok = np.ones(a.shape[:2], bool) if saturated is None else ~np.asarray(saturated, bool)
    n = int(ok.sum())
    if n < 100:
        raise DataError(f"{names[0]}, {names[1]}: fewer than 100 unsaturated pixels in the pair")
    mean = 0.5 * (a[ok] + b[ok]).mean(axis=0)
    variance = np.asarray(photosites, float) * 0.5 * (a[ok] - b[ok]).var(axis=0, ddof=1)
    return PairStatistics(float(exposure_s), mean, variance, n, 1.0 - n / ok.size, tuple(names),
                          tuple(int(p) for p in photosites))


def _origin_slope(x, y, var_y) -> tuple[float, float]:
    """Least-squares slope of y = k·x and its 1σ: the larger of the one from
    the residuals and the one the points' own sampling variances ``var_y`` give."""
    sxx = float(np.dot(x, x))
    k = float(np.dot(x, y)) / sxx
    dof = len(x) - 1
    s2 = float(np.sum((y - k * x) ** 2)) / dof if dof > 0 else 0.0
    propagated = float(np.dot(x**2, var_y)) / sxx**2
    return k, float(np.sqrt(max(s2 / sxx, propagated)))


def _line_sigmas(x, var_y) -> tuple[float, float]:
    """1σ of a least-squares line's intercept and slope from the points' sampling variances ``var_y``."""
    dx = x - x.mean()
    sxx = float(np.dot(dx, dx))
    c_slope = dx / sxx
    c_intercept = 1.0 / len(x) - x.mean() * c_slope
    return float(np.sqrt(np.dot(c_intercept**2, var_y))), float(np.sqrt(np.dot(c_slope**2, var_y)))


def _line(x, y, what: str):
    if len(set(np.round(x, 12))) < 2:
        raise DataError(f"{what}: need pairs at two exposure times at least")
    return stats.linregress(x, y)


def _channel(c, flats, darks, saturation_dn) -> ChannelNoise:
    td = np.array([d.exposure_s for d in darks])
    dark_mean = _line(td, np.array([d.mean[c] for d in darks]), "dark pairs")
    dark_var = _line(td, np.array([d.variance[c] for d in darks]), "dark pairs")
    tf = np.array([f.exposure_s for f in flats])
    mu = np.array([f.mean[c] for f in flats]) - (dark_mean.intercept + dark_mean.slope * tf)
    var = np.array([f.variance[c] for f in flats]) - (dark_var.intercept + dark_var.slope * tf)
    clean = np.array([f.saturated_fraction <= _MAX_SATURATED for f in flats])
    fit = clean & (mu > 0) & (mu <= _PTC_MAX * saturation_dn)
    if fit.sum() < 2:
        raise DataError(f"channel {CHANNELS[c]}: {int(fit.sum())} flat pair(s) unsaturated and below "
                        f"{100 * _PTC_MAX:.0f} % of saturation; the gain needs two at least")
    var_var = np.array([f.variance_of_variance()[c] for f in flats])
    k, k_sigma = _origin_slope(mu[fit], var[fit], var_var[fit])
    if not k > 0:
        raise DataError(f"channel {CHANNELS[c]}: the flat pairs' variance does not grow with their signal "
                        "(are the flats lit?)")
    a = max(dark_var.intercept - _QUANTISATION_DN2, 0.0)
    a_sigma = max(dark_var.intercept_stderr, _line_sigmas(td, np.array([d.variance_of_variance()[c] for d in darks]))[0])
    read_e = np.sqrt(a) / k
    read_sigma = np.hypot(a_sigma / (2 * np.sqrt(a) * k) if a > 0 else 0.0, read_e * k_sigma / k)
    dark_e = dark_mean.slope / k
    slope_sigma = max(dark_mean.stderr, _line_sigmas(td, np.array([d.variance_of_mean()[c] for d in darks]))[1])
    dark_sigma = np.hypot(slope_sigma / k, dark_e * k_sigma / k)
    lin = clean & (mu >= _LINEARITY_RANGE[0] * saturation_dn) & (mu <= _LINEARITY_RANGE[1] * saturation_dn)
    le = float("nan")
    if lin.sum() >= 3 and len(set(tf[lin])) >= 2:
        line = stats.linregress(tf[lin], mu[lin])
        pred = line.intercept + line.slope * tf[lin]
        delta = 100.0 * (mu[lin] - pred) / pred
        le = float((delta.max() - delta.min()) / 2)
    return ChannelNoise(k, k_sigma, float(read_e), float(read_sigma), float(dark_e), float(dark_sigma), le,
                        int(fit.sum()))


def photon_transfer(flats: list[PairStatistics], darks: list[PairStatistics], saturation_dn) -> NoiseCalibration:
    """Gain, read noise, dark current and linearity error per channel (module
    docstring) from flat and dark pair statistics; ``saturation_dn`` (3,) the
    saturation signal above black per channel."""
    if len(flats) < 2:
        raise DataError(f"{len(flats)} flat pair(s): photon transfer needs two exposure times at least")
    if len(darks) < 2:
        raise DataError(f"{len(darks)} dark pair(s): the read noise and dark current need two exposure times at least")
    sat = np.broadcast_to(np.asarray(saturation_dn, float), (3,))
    chans = {name: _channel(c, flats, darks, sat[c]) for c, name in enumerate(CHANNELS)}
    return NoiseCalibration(chans, len(flats), len(darks), sat.copy(), list(flats), list(darks))


def photon_transfer_figure(results: dict[str, NoiseCalibration], path) -> None:
    """PNG at ``path``: per camera, the photon transfer curve (temporal
    variance over mean signal above dark, per channel, with the fitted gain
    line) and the dark signal over the exposure time."""
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from ..store.atomic import atomic_write_bytes

    fig = Figure(figsize=(9, 3.2 * len(results)), layout="constrained")
    axes = fig.subplots(len(results), 2, squeeze=False)
    colours = {"R": "tab:red", "G": "tab:green", "B": "tab:blue"}
    for (cid, res), (ptc, dark) in zip(results.items(), axes):
        td = np.array([d.exposure_s for d in res.darks])
        for c, name in enumerate(CHANNELS):
            ch = res.channels[name]
            dm = stats.linregress(td, [d.mean[c] for d in res.darks])
            dv = stats.linregress(td, [d.variance[c] for d in res.darks])
            tf = np.array([f.exposure_s for f in res.flats])
            mu = np.array([f.mean[c] for f in res.flats]) - (dm.intercept + dm.slope * tf)
            var = np.array([f.variance[c] for f in res.flats]) - (dv.intercept + dv.slope * tf)
            ptc.plot(mu, var, "o", ms=4, color=colours[name], label=f"{name}: K {ch.gain_dn_per_e:.4f} DN/e⁻")
            ptc.plot([0, mu.max()], [0, ch.gain_dn_per_e * mu.max()], "-", lw=0.8, color=colours[name])
            dark.plot(td, [d.mean[c] for d in res.darks], "o-", ms=4, color=colours[name],
                      label=f"{name}: {ch.dark_current_e_per_s:.2f} e⁻/s, read {ch.read_noise_e:.2f} e⁻")
        ptc.axvline(_PTC_MAX * float(res.saturation_dn.min()), color="grey", lw=0.6, ls=":")
        ptc.set(title=f"{cid}: photon transfer", xlabel="mean signal above dark (DN)", ylabel="temporal variance (DN²)")
        dark.set(title=f"{cid}: dark signal", xlabel="exposure (s)", ylabel="mean dark signal above black (DN)")
        ptc.legend(fontsize=8)
        dark.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=100, format="png")
    atomic_write_bytes(path, buf.getvalue())

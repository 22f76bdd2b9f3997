"""Each light's intensity and colour from a white reference on the holder.

A near-Lambertian white standard of known reflectance ρ_c (per channel;
BRDF ρ_c/π) lies on the holder in place of the sample.  Each light alone
gives, at a texel x of the target seen by a camera of response k_c (DN/s
per unit radiance, the calibration's ``radiometric``), the rate

    r_c(x) = k_c · I_c / d² · ρ_c/π · cos θ_i,    d = |x_l − x|,  cos θ_i = (x_l − x)_z / d

(the radiometry of :mod:`btfkit.rig.sim.optics` and of the BTF value in
processing), so each seen texel gives an estimate of the light's intensity

    I_c = π · d² · r_c(x) / (k_c · ρ_c · cos θ_i),

with the light's calibrated position.  A camera's estimate is the mean over
the target's texels (a border of ``border`` texels left out, and texels with
a saturated pixel), its 1σ the standard error of that mean; the light's is
the mean over the cameras, its 1σ the standard error over them combined with
the cameras' own and, where the calibration gives the light position's
covariance, with the position's (I ∝ d²: 2·σ_d/d along the line from the
sample centre to the light).  Because the same k_c divides the sample's rate in
processing, the BTF value then rests on the white reference: k_c cancels.

From the intensities: ``relative``, the light's mean over channels over the
mean of all lights' (its brightness among the dome's); ``rgb``, its channel
ratios I_c / mean(I); ``xy``, the CIE 1931 chromaticity of I taken as linear
RGB of ``colourspace`` (colour-science's ``RGB_to_XYZ``).  Colours are
compared by CIEDE2000 at equal luminance (:func:`light_colour_difference`).

Input rates are half-size linear RGB in DN/s above the frame with every
light off (so ambient light and the black level cancel).  A light whose
frames show no signal on the target, or an all-off frame that is lit, is a
one-line :class:`~btfkit.errors.DataError`: the light does not switch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import colour
import numpy as np

from ..errors import DataError
from ..store.calibration import Calibration

__all__ = ["WhiteFrame", "LightRadiometry", "light_radiometry", "calibration_with_radiometry",
           "light_colour_difference", "LightDrift", "light_drift", "check_off_frame", "MIN_SNR",
           "WHITE_REFERENCE_ALBEDO", "light_radiometry_figure"]

#: The default white reference: sintered PTFE, reflectance about 0.99 over the visible.
WHITE_REFERENCE_ALBEDO = (0.99, 0.99, 0.99)
#: A light's frames must show the target at this median signal-to-noise at least.
MIN_SNR = 5.0


@dataclass
class WhiteFrame:
    """One camera's view of the white reference under one light.

    rate (H/2, W/2, 3) DN/s above the all-off frame; saturated (H/2, W/2)
    bool; noise (3,) 1σ of one pixel's rate at zero signal (from the all-off
    frame); name for messages."""

    rate: np.ndarray
    saturated: np.ndarray
    noise: np.ndarray
    name: str = ""


@dataclass
class LightRadiometry:
    id: str
    intensity: np.ndarray  # (3,)
    sigma: np.ndarray  # (3,)
    n_cameras: int
    n_texels: int
    relative: float = float("nan")
    relative_sigma: float = float("nan")
    rgb: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    rgb_sigma: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    xy: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    per_camera: dict = field(default_factory=dict)  # camera → intensity (3,)


def _target_texels(cal: Calibration, border: int) -> tuple[np.ndarray, np.ndarray]:
    g = cal.grid
    if 2 * border >= min(g.rows, g.cols):
        raise DataError(f"a border of {border} texels leaves nothing of the {g.rows}×{g.cols} target")
    centres = g.centres()[border:g.rows - border, border:g.cols - border].reshape(-1, 3)
    return centres, np.arange(len(centres))


def _camera_estimate(frame: WhiteFrame, cam, k_cam, light_pos, albedo, centres):
    """(mean intensity (3,), its standard error (3,), texels used, median SNR) of one camera."""
    px = cam.project(centres)
    h, w = frame.rate.shape[:2]
    # half-size pixel (i, j) is centred on full-resolution (2j + 0.5, 2i + 0.5)
    j = np.rint((px[:, 0] - 0.5) / 2).astype(int)
    i = np.rint((px[:, 1] - 0.5) / 2).astype(int)
    inside = (cam.to_camera(centres)[:, 2] > 0) & (i >= 0) & (i < h) & (j >= 0) & (j < w)
    i, j, pts = i[inside], j[inside], centres[inside]
    keep = ~frame.saturated[i, j]
    v = np.asarray(light_pos, float) - pts
    d = np.linalg.norm(v, axis=1)
    cos_i = v[:, 2] / d
    keep &= cos_i > 0.05
    if keep.sum() < 10:
        return None
    r = frame.rate[i[keep], j[keep]]
    snr = float(np.median(r.mean(axis=1) / max(float(np.mean(frame.noise)), 1e-30)))
    est = np.pi * (d[keep] ** 2)[:, None] * r / (np.asarray(k_cam)[None, :] * np.asarray(albedo)[None, :]
                                                  * cos_i[keep][:, None])
    return est.mean(axis=0), est.std(axis=0, ddof=1) / np.sqrt(len(est)), int(keep.sum()), snr


def _combine(estimates):
    means = np.array([e[0] for e in estimates])
    own = np.array([e[1] for e in estimates])
    mean = means.mean(axis=0)
    sigma = np.sqrt(np.sum(own**2, axis=0)) / len(means)
    if len(means) > 1:
        sigma = np.hypot(sigma, means.std(axis=0, ddof=1) / np.sqrt(len(means)))
    return mean, sigma


def light_radiometry(frames: dict[str, dict[str, WhiteFrame]], cal: Calibration, albedo, *, border: int = 3,
                     colourspace: str = "sRGB") -> dict[str, LightRadiometry]:
    """{light: :class:`LightRadiometry`} from ``frames`` {light: {camera:
    :class:`WhiteFrame`}} of the white reference of reflectance ``albedo``
    (3,), with the cameras' responses and the lights' positions of ``cal``."""
    rho = np.broadcast_to(np.asarray(albedo, float), (3,))
    if not np.all((rho > 0) & (rho <= 1)):
        raise DataError(f"white reference albedo {rho.tolist()}: each channel must lie in (0, 1]")
    centres, _ = _target_texels(cal, border)
    out = {}
    for lid, per in frames.items():
        lc = cal.light(lid)
        ests, per_cam, snrs = [], {}, {}
        for cid, fr in per.items():
            cc = cal.camera(cid)
            e = _camera_estimate(fr, cc.camera, cc.radiometric, lc.position, rho, centres)
            if e is None:
                continue
            snrs[cid] = e[3]
            if e[3] >= MIN_SNR:
                ests.append(e)
                per_cam[cid] = e[0]
        if not ests:
            seen = ", ".join(f"{c} {s:.1f}" for c, s in snrs.items()) or "no camera sees the target"
            raise DataError(f"light {lid}: no signal on the white reference (median SNR {seen}; needs "
                            f"{MIN_SNR:g}): the light does not switch on")
        mean, sigma = _combine(ests)
        if lc.covariance is not None:  # I ∝ d²: the position's 1σ along the line to the sample centre
            d = float(np.linalg.norm(lc.position))
            along = np.asarray(lc.position, float) / d
            sigma = np.hypot(sigma, mean * 2.0 * np.sqrt(max(float(along @ lc.covariance @ along), 0.0)) / d)
        out[lid] = LightRadiometry(lid, mean, sigma, len(ests), sum(e[2] for e in ests), per_camera=per_cam)
    _relative_and_colour(out, colourspace)
    return out


def _relative_and_colour(lights: dict[str, LightRadiometry], colourspace: str) -> None:
    if not lights:
        return
    levels = np.array([l.intensity.mean() for l in lights.values()])
    level_sig = np.array([np.sqrt(np.sum(l.sigma**2)) / 3 for l in lights.values()])
    ref = levels.mean()
    space = colour.RGB_COLOURSPACES[colourspace]
    for (lid, l), lev, sig in zip(lights.items(), levels, level_sig):
        l.relative = float(lev / ref)
        l.relative_sigma = float(sig / ref)
        l.rgb = l.intensity / lev
        l.rgb_sigma = l.sigma / lev
        l.xy = np.asarray(colour.XYZ_to_xy(colour.RGB_to_XYZ(l.intensity, space, apply_cctf_decoding=False)))


def light_colour_difference(rgb_a, rgb_b, colourspace: str = "sRGB") -> float:
    """CIEDE2000 between two lights' colours (linear RGB of ``colourspace``),
    both scaled to luminance Y = 1 so that only their chromaticity counts,
    in CIELAB of the colourspace's white point."""
    space = colour.RGB_COLOURSPACES[colourspace]
    labs = []
    for rgb in (rgb_a, rgb_b):
        xyz = colour.RGB_to_XYZ(np.asarray(rgb, float), space, apply_cctf_decoding=False)
        labs.append(colour.XYZ_to_Lab(xyz / xyz[1], space.whitepoint))
    return float(colour.delta_E(labs[0], labs[1], method="CIE 2000"))


def check_off_frame(median_dn: float, noise_dn: float, camera_id: str) -> None:
    """The all-off frame of ``camera_id`` must not show the target lit."""
    if median_dn > max(MIN_SNR * noise_dn, 1.0):
        raise DataError(f"camera {camera_id}: with every light off the white reference reads {median_dn:.1f} DN "
                        f"above black (noise {noise_dn:.2f} DN): a light does not switch off, or the room is not dark")


def calibration_with_radiometry(cal: Calibration, lights: dict[str, LightRadiometry], albedo, *, source: str,
                                colourspace: str = "sRGB") -> Calibration:
    """``cal`` with the measured intensities in ``lights[].intensity`` (what
    processing divides by) and the measurement in ``lights_radiometry``."""
    import copy

    new = copy.deepcopy(cal)
    section = {"source": source, "reference_albedo": [float(a) for a in np.broadcast_to(albedo, (3,))],
               "colourspace": colourspace, "lights": {}}
    prior = (cal.lights_radiometry or {}).get("lights", {})
    for lc in new.lights:
        r = lights.get(lc.id)
        if r is None:
            if lc.id in prior:
                section["lights"][lc.id] = prior[lc.id]
            continue
        nominal = prior.get(lc.id, {}).get("nominal_intensity", np.asarray(lc.intensity, float).tolist())
        section["lights"][lc.id] = {
            "intensity": r.intensity.tolist(), "sigma": r.sigma.tolist(), "relative": r.relative,
            "relative_sigma": r.relative_sigma, "rgb": r.rgb.tolist(), "rgb_sigma": r.rgb_sigma.tolist(),
            "xy": r.xy.tolist(), "nominal_intensity": nominal, "n_cameras": r.n_cameras, "n_texels": r.n_texels,
        }
        lc.intensity = r.intensity.copy()
    new.lights_radiometry = section
    return new


@dataclass
class LightDrift:
    id: str
    passed: bool
    drift_percent: np.ndarray  # (3,) now against the reference, per channel
    sigma_percent: np.ndarray  # (3,) 1σ of the measurement now

    def line(self) -> str:
        d = ", ".join(f"{c} {v:+.2f} %" for c, v in zip("RGB", self.drift_percent))
        return f"{self.id}: {'PASS' if self.passed else 'FAIL'}  output {d} (1σ {self.sigma_percent.max():.2f} %)"


def light_drift(reference: Calibration, now: dict[str, LightRadiometry], limit_percent: float) -> list[LightDrift]:
    """Each light's output now against the reference calibration's intensity;
    it fails when any channel moved by more than ``limit_percent``."""
    out = []
    for lid, r in now.items():
        ref = np.asarray(reference.light(lid).intensity, float)
        drift = 100.0 * (r.intensity / ref - 1.0)
        out.append(LightDrift(lid, bool(np.all(np.abs(drift) <= limit_percent)), drift, 100.0 * r.sigma / ref))
    return out


def light_radiometry_figure(lights: dict[str, LightRadiometry], path, truth: dict | None = None) -> None:
    """PNG at ``path``: each light's relative intensity with its 1σ (and the
    truth where given), and its chromaticity on the CIE 1931 xy plane."""
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from ..store.atomic import atomic_write_bytes

    ids = list(lights)
    fig = Figure(figsize=(11, 4), layout="constrained")
    bars, xy = fig.subplots(1, 2, width_ratios=[2, 1])
    rel = np.array([lights[i].relative for i in ids])
    bars.bar(ids, rel, yerr=[lights[i].relative_sigma for i in ids], color="0.7", label="measured")
    if truth:
        levels = np.array([np.mean(truth[i]) for i in ids])
        bars.plot(ids, levels / levels.mean(), "k_", ms=14, label="truth")
    bars.set(title="relative intensity", ylim=(0, max(1.3, float(rel.max()) * 1.1)))
    bars.tick_params(axis="x", labelrotation=90, labelsize=8)
    bars.legend(fontsize=8)
    pts = np.array([lights[i].xy for i in ids])
    xy.plot(pts[:, 0], pts[:, 1], "o", ms=4, color="tab:orange")
    for i, p in zip(ids, pts):
        xy.annotate(i, p, fontsize=6)
    xy.set(title="chromaticity (CIE 1931)", xlabel="x", ylabel="y", aspect="equal")
    buf = io.BytesIO()
    fig.savefig(buf, dpi=100, format="png")
    atomic_write_bytes(path, buf.getvalue())

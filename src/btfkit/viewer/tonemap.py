"""From scene-referred renders to pictures people look at.

A render is linear radiance; an 8-bit preview of it needs an exposure and a
curve that rolls highlights off instead of clipping them (a glossy band at
pure white shows nothing of its shape):

* :func:`auto_exposure`: the photographic key of Reinhard et al.,
  "Photographic tone reproduction for digital images" (SIGGRAPH 2002):
  the log-average luminance of the lit pixels is mapped to the key 0.18
  (black background pixels, which are no part of the picture, are left
  out) — unless that would put the brightest channel of a lit pixel past
  :data:`X_WHITE`, where the filmic curve's 8-bit code reaches 255: then
  the exposure is lowered until it does not, so no highlight is clipped
  (a glossy band under a light near its mirror direction can be a
  hundred times the key).
* :func:`filmic`: the ACES filmic curve as fitted by K. Narkowicz ("ACES
  Filmic Tone Mapping Curve", 2016), f(x) = x(2.51x + 0.03) / (x(2.43x +
  0.59) + 0.14), per channel, clipped to [0, 1]: a toe, a near-linear
  middle and a shoulder that reaches the 8-bit sRGB code 255 (254.5/255,
  display-linear 0.9955) at x ≈ 6.38, 5.1 stops above the key's mid grey.
  The result is display-linear; the sRGB encoding follows
  (:func:`btfkit.viewer.render.save_png`).

``--tonemap none --exposure F`` keeps the linear scaling (for measurements);
EXR output is always linear.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KEY", "X_WHITE", "TONEMAPS", "auto_exposure", "filmic", "apply_tonemap", "resolve_exposure"]

#: the photographic key: mid grey
KEY = 0.18


def _x_white() -> float:
    """The x where filmic(x), sRGB-encoded, reaches 254.5/255 (where 8-bit
    rounding gives 255): the positive root of f(x) = t, i.e. of
    (2.51 − 2.43t)x² + (0.03 − 0.59t)x − 0.14t = 0, t the display-linear
    value of that code."""
    import colour

    t = float(colour.cctf_decoding(254.5 / 255.0, function="sRGB"))
    a, b, c = 2.51 - 2.43 * t, 0.03 - 0.59 * t, -0.14 * t
    return float((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a))


#: the exposure-scaled value past which filmic() gives the 8-bit code 255 (≈ 6.377, 5.1 stops above mid grey);
#: auto exposure keeps the brightest channel just below it
X_WHITE = _x_white() * (1 - 1e-6)
TONEMAPS = ("filmic", "none")

# Rec. 709 / sRGB luminance weights
_LUMA = np.array([0.2126, 0.7152, 0.0722])


def auto_exposure(linear_rgb, key: float = KEY) -> float:
    """The exposure that maps the log-average luminance of the image's lit
    (finite, positive) pixels to ``key``, lowered if needed so that their
    brightest channel stays at or below :data:`X_WHITE` (no code 255); 1.0
    for an image with none."""
    rgb = np.asarray(linear_rgb, dtype=np.float64)[..., :3]
    lum = rgb @ _LUMA
    ok = np.isfinite(lum) & (lum > 0)
    if not ok.any():
        return 1.0
    log_avg = float(np.exp(np.mean(np.log(lum[ok]))))
    brightest = float(rgb[ok].max())
    return float(min(key / log_avg, X_WHITE / brightest))


def filmic(x) -> np.ndarray:
    """The ACES filmic curve (Narkowicz's fit) of exposure-scaled linear
    values, clipped to [0, 1]; +inf gives 1, values ≤ 0 give 0."""
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        y = (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)
    y = np.where(np.isposinf(x), 1.0, y)
    return np.clip(y, 0.0, 1.0)


def apply_tonemap(scaled_rgb, tonemap: str) -> np.ndarray:
    """``tonemap`` ("filmic" or "none") of exposure-scaled linear values."""
    if tonemap == "filmic":
        return filmic(scaled_rgb)
    if tonemap == "none":
        return np.asarray(scaled_rgb, dtype=np.float64)
    from ..errors import ConfigError

    raise ConfigError(f"tone map {tonemap!r}: one of {', '.join(TONEMAPS)}")


def resolve_exposure(exposure, linear_rgb) -> float:
    """A number as it is; "auto": :func:`auto_exposure` of the image."""
    if isinstance(exposure, str):
        if exposure != "auto":
            from ..errors import ConfigError

            raise ConfigError(f"exposure {exposure!r}: a positive number or 'auto'")
        return auto_exposure(linear_rgb)
    return float(exposure)

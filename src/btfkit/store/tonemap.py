"""From scene-referred renders to pictures people look at.

A render is linear radiance; an 8-bit preview of it needs an exposure and a
curve that rolls highlights off instead of clipping them (a glossy band at
pure white shows nothing of its shape), without sinking the rest into black
when a highlight is thousands of times brighter than the diffuse surround:

* :func:`auto_exposure`: the photographic key of Reinhard et al.,
  "Photographic tone reproduction for digital images" (SIGGRAPH 2002):
  the log-average luminance of the lit pixels is mapped to the key 0.18
  (black background pixels, which are no part of the picture, are left
  out).  The exposure follows the luminance, not the highlight: the
  highlight is what the curve's shoulder is for.
* :func:`filmic`: the ACES filmic curve as fitted by K. Narkowicz ("ACES
  Filmic Tone Mapping Curve", 2016), f(x) = x(2.51x + 0.03) / (x(2.43x +
  0.59) + 0.14), per channel, clipped to [0, 1]: a toe, a near-linear
  middle and a shoulder that reaches the 8-bit sRGB code 255 (254.5/255,
  display-linear 0.9955) at x ≈ 6.38 (:data:`X_WHITE`), 5.1 stops above
  the key's mid grey.
* :func:`display_encode`, the whole preview transform: the filmic curve,
  sRGB-encoded; when the image's brightest exposed channel (``white``)
  lies beyond :data:`X_D_WHITE` (where the curve reaches code 254), a
  logarithmic shoulder takes over above a knee k:
  the encoded value D(x) = D(k) + s·ln(x/k), so every stop above the knee
  gets the same share of the display and ``white`` lands on
  :data:`D_WHITE` (code 254): a highlight keeps its shape whatever its
  range, nothing reaches code 255, and the diffuse surround stays at the
  key instead of sinking into black.  The knee comes down from the top of
  the curve to the key as the range grows (:func:`shoulder`).

``--tonemap none --exposure F`` keeps the linear scaling (for measurements);
EXR output is always linear.

The curve sits here, below every stage, so that everything that turns
linear values into a picture uses this one implementation: renders,
the viewer's window and web page (:mod:`btfkit.viewer.tonemap` re-exports
it), the run report and the thumbnail sheets of ``btfkit info``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KEY", "X_WHITE", "X_D_WHITE", "D_WHITE", "KNEE_MIN", "SHOULDER_STOPS", "TONEMAPS", "auto_exposure",
           "filmic", "shoulder", "display_encode", "apply_tonemap", "resolve_exposure", "brightest"]

#: the photographic key: mid grey
KEY = 0.18


#: the encoded value the logarithmic shoulder gives the brightest channel (8-bit code 254)
D_WHITE = 254.25 / 255.0
#: the shoulder's knee never falls below the key: the diffuse surround stays on the curve
KNEE_MIN = KEY
#: the stops of the brightest value past the curve's top over which the knee comes down to the key
SHOULDER_STOPS = 2.0
TONEMAPS = ("filmic", "none")

# Rec. 709 / sRGB luminance weights
_LUMA = np.array([0.2126, 0.7152, 0.0722])


def brightest(linear_rgb) -> float:
    """The largest finite channel of the image's lit pixels (0 for none)."""
    rgb = np.asarray(linear_rgb, dtype=np.float64)[..., :3]
    ok = np.isfinite(rgb).all(-1) & ((rgb @ _LUMA) > 0)
    return float(rgb[ok].max()) if ok.any() else 0.0


def auto_exposure(linear_rgb, key: float = KEY) -> float:
    """The exposure that maps the log-average luminance of the image's lit
    (finite, positive) pixels to ``key``; 1.0 for an image with none.  The
    highlights are the tone curve's business (:func:`display_encode`)."""
    rgb = np.asarray(linear_rgb, dtype=np.float64)[..., :3]
    lum = rgb @ _LUMA
    ok = np.isfinite(lum) & (lum > 0)
    if not ok.any():
        return 1.0
    return float(key / np.exp(np.mean(np.log(lum[ok]))))


def filmic(x) -> np.ndarray:
    """The ACES filmic curve (Narkowicz's fit) of exposure-scaled linear
    values, clipped to [0, 1]; +inf gives 1, values ≤ 0 give 0."""
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        y = (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)
    y = np.where(np.isposinf(x), 1.0, y)
    return np.clip(y, 0.0, 1.0)


def _srgb(y):
    """The sRGB encoding (IEC 61966-2-1) of display-linear [0, 1] values."""
    y = np.clip(np.asarray(y, dtype=np.float64), 0.0, 1.0)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1 / 2.4) - 0.055)


def _x_of(code: float) -> float:
    """The x where the encoded filmic curve reaches ``code`` (of 255): the
    positive root of (2.51 − 2.43t)x² + (0.03 − 0.59t)x − 0.14t = 0, t the
    display-linear value of that code."""
    import colour

    t = float(colour.cctf_decoding(code / 255.0, function="sRGB"))
    a, b, c = 2.51 - 2.43 * t, 0.03 - 0.59 * t, -0.14 * t
    return float((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a))


#: the exposure-scaled value past which filmic() gives the 8-bit code 255 (≈ 6.377, 5.1 stops above mid grey)
X_WHITE = _x_of(254.5) * (1 - 1e-6)
#: where the plain curve itself reaches D_WHITE
X_D_WHITE = _x_of(D_WHITE * 255.0)


def shoulder(white) -> tuple[float, float] | None:
    """(knee k, slope s per unit ln x) of the logarithmic shoulder for the
    brightest exposed value ``white``, or None when the filmic curve holds
    it (``white`` ≤ x_w, where the curve reaches D_WHITE, or not finite).
    s = (D_WHITE − D(k)) / ln(``white``/k).  For a given ``white`` the lowest knee gives the
    highlight the most codes per stop (D is concave in ln x above the key,
    so s falls as k rises), and the lowest allowed is the key
    (:data:`KNEE_MIN`); but a knee dropping there at once would darken the
    upper mid-tones by a jump when ``white`` passes x_w, so the knee
    moves down geometrically from x_w (where the curve reaches D_WHITE) to
    the key over the first :data:`SHOULDER_STOPS` stops of ``white`` past
    x_w, and stays at the key beyond.  The shoulder lies below the curve
    (concave above the knee), so nothing displays brighter than it would."""
    white = float(white)
    if not (np.isfinite(white) and white > X_D_WHITE):
        return None
    t = min(1.0, np.log2(white / X_D_WHITE) / SHOULDER_STOPS)
    k = X_D_WHITE * (KNEE_MIN / X_D_WHITE) ** t
    return k, (D_WHITE - float(_srgb(filmic(k)))) / float(np.log(white / k))


def display_encode(scaled_rgb, tonemap: str = "filmic", white: float | None = None) -> np.ndarray:
    """The preview transform of exposure-scaled linear values: sRGB-encoded
    [0, 1] of ``tonemap`` "filmic" (with the :func:`shoulder` for ``white``,
    by default the image's own :func:`brightest`) or "none" (linear,
    clipped)."""
    x = np.asarray(scaled_rgb, dtype=np.float64)
    if tonemap == "none":
        return _srgb(x)
    if tonemap != "filmic":
        from ..errors import ConfigError

        raise ConfigError(f"tone map {tonemap!r}: one of {', '.join(TONEMAPS)}")
    d = _srgb(filmic(x))
    bend = shoulder(brightest(x) if white is None else white)
    if bend is not None:
        k, s = bend
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            log_part = float(_srgb(filmic(k))) + s * np.log(np.where(x > k, x, k) / k)
        d = np.where(x > k, np.clip(log_part, 0.0, 1.0), d)
    return d


def apply_tonemap(scaled_rgb, tonemap: str) -> np.ndarray:
    """``tonemap`` ("filmic" or "none") of exposure-scaled linear values,
    display-linear, without the shoulder (:func:`display_encode` is the
    preview transform)."""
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

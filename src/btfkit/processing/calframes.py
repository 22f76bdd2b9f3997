"""Dark frames and flat fields: per-camera calibration frames.

A dark frame is taken at the same exposure as the frame it corrects, with
every light off; its mean (DN above black, several frames averaged) holds
the fixed pattern the black level does not (dark current, hot pixels, amp
glow) and is subtracted from each bracket of that exposure.  A flat field
is a frame of a uniform, uniformly lit target; after its own dark is
subtracted, its per-channel ratio to its mean over the central tenth of the
image (the reference the radiometric calibration refers to) is the relative
response (vignetting, cos⁴ falloff, dust), and the merged rate is divided
by it (EMVA 1288 Release 4.0, §8: dark signal non-uniformity and photo-
response non-uniformity; the correction here is the standard
(raw − dark)/flat).

Added noise: the correction adds the dark mean's variance (σ²/N_dark) and
the flat's relative variance to each corrected value; take many calibration
frames.  Where the flat's response is below ``min_flat`` or the flat is
saturated or not finite, the corrected value is NaN, so the cube masks the
texel as invalid instead of amplifying noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from .raw import decode_raw

__all__ = ["CalibrationFrames", "load_calibration_frames", "mean_frame"]

#: Relative exposure difference within which a dark frame matches a bracket.
EXPOSURE_MATCH = 0.01


def mean_frame(paths, *, planes: bool = False) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Mean (H/2, W/2, 3) DN above black of the raw files ``paths`` (with
    ``planes``: (H/2, W/2, 4), each photosite of the 2×2 block apart, as
    :attr:`RawImage.planes`), where any of them is saturated, and their
    common exposure (None if unstated)."""
    total, bad, exposure = None, None, None
    for p in paths:
        r = decode_raw(p)
        values = r.planes if planes else r.rgb
        if total is None:
            total, bad, exposure = values.astype(np.float64), r.saturated.copy(), r.exposure_s
        else:
            if values.shape != total.shape:
                raise DataError(f"{p}: {r.rgb.shape[1] * 2}×{r.rgb.shape[0] * 2} differs from {paths[0]}")
            if (exposure is None) != (r.exposure_s is None) or (
                exposure is not None and abs(r.exposure_s / exposure - 1) > EXPOSURE_MATCH
            ):
                raise DataError(f"{p}: exposure {r.exposure_s} s differs from {paths[0]} ({exposure} s)")
            total += values
            bad |= r.saturated
    if total is None:
        raise DataError("calibration frames: no files given")
    return total / len(paths), bad, exposure


@dataclass
class CalibrationFrames:
    """Dark means by exposure {t_s: (H/2, W/2, C)} and the flat-field response
    (H/2, W/2, C) (None: no correction) of one camera; C is 3 (RGB) or 4
    (the photosites of each 2×2 block, ``planes``)."""

    darks: dict[float, np.ndarray] = field(default_factory=dict)
    flat: np.ndarray | None = None
    source: str = ""

    def dark_for(self, exposure_s: float, what: str = "") -> np.ndarray | None:
        """The dark mean for ``exposure_s``; None when no darks are configured.
        Darks configured but none at this exposure is a :class:`DataError`."""
        if not self.darks:
            return None
        for t, d in self.darks.items():
            if abs(exposure_s / t - 1) <= EXPOSURE_MATCH:
                return d
        have = ", ".join(f"{t:g}" for t in sorted(self.darks))
        raise DataError(f"{what}: no dark frame at exposure {exposure_s:g} s (darks at {have} s in {self.source})")

    def subtract_dark(self, rgb: np.ndarray, exposure_s: float, what: str = "") -> np.ndarray:
        d = self.dark_for(exposure_s, what)
        if d is None:
            return rgb
        if d.shape != rgb.shape:
            raise DataError(f"{what}: dark frame is {d.shape[1] * 2}×{d.shape[0] * 2}, image {rgb.shape[1] * 2}×{rgb.shape[0] * 2}")
        return (rgb - d).astype(np.float32)

    def divide_flat(self, rate: np.ndarray, what: str = "") -> np.ndarray:
        if self.flat is None:
            return rate
        if self.flat.shape != rate.shape:
            raise DataError(f"{what}: flat field is {self.flat.shape[1] * 2}×{self.flat.shape[0] * 2}, image {rate.shape[1] * 2}×{rate.shape[0] * 2}")
        return (rate / self.flat).astype(np.float32)


def load_calibration_frames(dark_paths=(), flat_paths=(), *, min_flat: float = 0.05, source: str = "",
                            planes: bool = False) -> CalibrationFrames:
    """Average the dark frames per exposure and build the flat response
    (see the module docstring) from raw files; ``planes``: per photosite of
    each 2×2 block (:attr:`RawImage.planes`) instead of per RGB channel."""
    by_t: dict[float, list] = {}
    for p in dark_paths:
        t = decode_raw(p).exposure_s
        if t is None:
            raise DataError(f"{p}: dark frame states no exposure time")
        key = next((k for k in by_t if abs(t / k - 1) <= EXPOSURE_MATCH), t)
        by_t.setdefault(key, []).append(p)
    darks = {}
    for t, ps in by_t.items():
        mean, hot, _ = mean_frame(ps, planes=planes)
        mean[hot] = np.nan  # saturated in the dark: nothing left to measure there
        darks[t] = mean.astype(np.float32)
    cf = CalibrationFrames(darks, None, source)
    flat_paths = list(flat_paths)
    if flat_paths:
        mean, sat, t = mean_frame(flat_paths, planes=planes)
        if t is not None and cf.darks:
            d = cf.dark_for(t, str(flat_paths[0]))
            mean = mean - d
        h, w = mean.shape[:2]
        centre = mean[int(0.45 * h):int(np.ceil(0.55 * h)) or 1, int(0.45 * w):int(np.ceil(0.55 * w)) or 1]
        ref = np.nanmean(centre.reshape(-1, mean.shape[2]), axis=0)
        if not np.all(ref > 0):
            raise DataError(f"{flat_paths[0]}: flat field is dark at the image centre (mean {ref.tolist()} DN)")
        flat = mean / ref
        flat[sat] = np.nan
        flat[~(flat >= min_flat)] = np.nan
        cf.flat = flat.astype(np.float32)
    return cf

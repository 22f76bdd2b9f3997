"""Exposure decisions from a raw frame: how much of it is saturated."""

from __future__ import annotations

import io

import numpy as np
import rawpy

from ..errors import DeviceError

__all__ = ["saturated_fraction", "next_brackets"]


def saturated_fraction(raw_bytes: bytes, margin: float = 0.98, source: str = "frame") -> float:
    """Fraction of raw pixels at or above ``margin`` × white level."""
    try:
        with rawpy.imread(io.BytesIO(raw_bytes)) as r:
            img = r.raw_image_visible
            white = float(r.white_level)
            return float(np.count_nonzero(img >= margin * white)) / img.size
    except (rawpy.LibRawError, OSError, ValueError) as e:
        raise DeviceError(f"{source}: the camera returned a frame LibRaw cannot read ({e.__class__.__name__})") from None


def next_brackets(base_s: float, step_stops: float, max_brackets: int) -> list[float]:
    """Exposure times base, base/2^step, base/2^(2·step), … (longest first)."""
    return [base_s / 2.0 ** (step_stops * k) for k in range(max_brackets)]

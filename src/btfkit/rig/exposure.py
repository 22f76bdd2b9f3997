"""Exposure brackets for a session plan (saturation is measured by :mod:`.frame_check`)."""

from __future__ import annotations

__all__ = ["next_brackets"]


def next_brackets(base_s: float, step_stops: float, max_brackets: int) -> list[float]:
    """Exposure times base, base/2^step, base/2^(2·step), … (longest first)."""
    return [base_s / 2.0 ** (step_stops * k) for k in range(max_brackets)]

"""``btfkit info``: what a session, cube, fit or calibration file holds."""

from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    """Adds the ``info`` parser (built out in this module)."""

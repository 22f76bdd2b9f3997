"""``btfkit run``: a capture session to a fitted, rendered, reported result."""

from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    """Adds the ``run`` parser (built out in this module)."""

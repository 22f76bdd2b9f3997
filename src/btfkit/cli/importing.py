"""``btfkit importing``: command group (see ``register``)."""

from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    """Add this group's parsers to the top-level subparsers ``sub``."""

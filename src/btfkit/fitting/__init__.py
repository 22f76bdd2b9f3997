"""btfkit.fitting."""

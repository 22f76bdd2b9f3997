"""btfkit.store."""

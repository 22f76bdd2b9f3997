"""btfkit.config."""

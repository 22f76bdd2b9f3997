"""btfkit.processing."""

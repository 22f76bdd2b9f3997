"""btfkit.processing.formats."""

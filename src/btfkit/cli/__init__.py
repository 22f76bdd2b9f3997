"""btfkit.cli."""

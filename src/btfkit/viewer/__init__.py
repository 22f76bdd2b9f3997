"""btfkit.viewer."""

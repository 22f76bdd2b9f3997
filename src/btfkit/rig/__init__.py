"""btfkit.rig."""

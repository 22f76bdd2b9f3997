"""btfkit.rig.sim."""

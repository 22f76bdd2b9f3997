"""btfkit.rig.lights."""

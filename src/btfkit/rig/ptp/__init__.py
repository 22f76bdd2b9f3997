"""btfkit.rig.ptp."""

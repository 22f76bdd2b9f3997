"""btfkit.calibration."""

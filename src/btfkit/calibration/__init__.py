"""Calibration: ChArUco boards, detection, intrinsics with uncertainty, dome
extrinsics, light positions, and the pre-measurement check."""

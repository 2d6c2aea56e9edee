"""Eye-in-hand calibration: ChArUco target, pose sets, hand-eye solve and refinement, calibration file."""

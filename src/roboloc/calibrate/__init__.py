"""roboloc.calibrate."""

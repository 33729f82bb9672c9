"""roboloc.eval."""

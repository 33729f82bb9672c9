"""roboloc.experiments."""

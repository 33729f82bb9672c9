"""roboloc.sim."""

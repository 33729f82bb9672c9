"""roboloc.io."""

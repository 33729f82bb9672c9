"""roboloc.cli."""

"""roboloc.report."""

"""servotune.report."""

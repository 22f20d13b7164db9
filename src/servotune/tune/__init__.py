"""servotune.tune."""

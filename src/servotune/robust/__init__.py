"""servotune.robust."""

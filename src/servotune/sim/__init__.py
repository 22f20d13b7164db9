"""servotune.sim."""

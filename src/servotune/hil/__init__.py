"""servotune.hil."""

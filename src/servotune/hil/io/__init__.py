"""servotune.hil.io."""

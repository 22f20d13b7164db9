"""servotune.studies."""

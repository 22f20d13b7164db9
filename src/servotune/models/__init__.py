"""servotune.models."""

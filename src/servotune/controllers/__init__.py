"""servotune.controllers."""

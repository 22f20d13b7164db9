"""servotune.ident."""

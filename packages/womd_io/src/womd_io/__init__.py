"""womd_io."""

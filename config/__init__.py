"""xrtk.config."""

"""xrtk.plugins."""

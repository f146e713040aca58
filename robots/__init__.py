"""xrtk.robots."""

"""xrtk.devices."""

"""Training: presets and the loop that fits the dynamics model on normal episodes."""

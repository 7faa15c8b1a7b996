"""Inference masks, detectors and their fitting on validation episodes."""

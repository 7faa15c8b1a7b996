"""Evaluation against ground truth: metrics and the evaluate stage."""

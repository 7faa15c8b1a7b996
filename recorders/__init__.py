"""Gymnasium wrappers and scenario environments that write episodes to MCAP."""

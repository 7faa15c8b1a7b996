"""Robustness checks: every command that reads a file, run on damaged and hostile inputs."""

"""Helpers for testing readers against damaged files: seeded mutations of MCAP logs and a harness
that runs the CLI on each mutant and checks it fails cleanly (see ``docs/robustness.md``)."""

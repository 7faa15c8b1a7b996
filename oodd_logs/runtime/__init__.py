"""Process-wide settings for the CLI and worker processes: allocator tuning, signal handling."""

"""Scanning logs: judging every snippet, spans, and running many files on many cores."""

"""Log I/O: the episode log format on MCAP, readers with salvage, foreign logs through a log spec, the writer."""

"""What a scan writes for people: the sidecar MCAP and the Rerun recording."""

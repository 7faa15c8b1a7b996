"""Speed and memory benchmarks: reading, recording, the model, the scan and its outputs."""

"""Host-side I/O: checkpoints, run directories, MCAP writers, the run log, progress lines."""

"""envs: MJX differential-drive robot environments with depth vision (knows nothing of bac)."""

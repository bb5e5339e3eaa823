"""Moment propagation and weight posteriors (``gaussian``, ``variational``); knows nothing of RL."""

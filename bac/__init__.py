"""bac: Bayesian Actor-Critic for robust active SLAM, in pure JAX."""

__version__ = "0.1.0"

"""The learning layer: networks, losses, policy, returns, rollout, the A2C step, perturbations.

Built on ``bac.core``; reads a ``bac.base.config.Config`` only when functions are built, never
inside traced code.
"""

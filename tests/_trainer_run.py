"""One short CPU training run shared by test_train, test_mcap and test_foxglove (trained once per
suite, also under pytest-xdist: see conftest; compiling the train step costs most of its time)."""

from __future__ import annotations

from pathlib import Path

from bac import runner
from bac.base import config

# Bayes agent, tiny actor, a big empty room and short episodes: collisions are rare, so the
# lesson "go forward" (+1 per step, turns -0.1) is learnable in a few dozen updates on CPU.
# Batch norm is off here: the authors' actor has no biases and normalises every conv over the
# batch, so in a room where every image looks alike it cannot express a global preference.
# The one-step TD advantage (the paper's) gives the cleanest signal for this short run.
SHORT_RUN = [
    "env.name=empty", "env.size=40.0", "env.max_steps=50", "env.physics=kinematic",
    "env.map_cell_size=0.25",  # a 40 m room at the default 0.05 m is 650k cells per env on CPU
    "agent.kind=bayes", "agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]",
    "agent.actor_batch_norm=false", "agent.actor_init_std=0.2", "agent.advantage=td",
    "agent.critic_channels=[8,16,16]", "agent.critic_hidden=[64]",  # default.toml's narrow critic
    "agent.learning_rate=3e-3", "agent.critic_learning_rate=1e-3", "agent.entropy_coef=0.0",
    "train.num_envs=16", "agent.rollout_steps=16", "train.total_env_steps=5120",  # 20 updates
    "train.checkpoint_every_updates=10", "log.every_updates=10", "log.segment_updates=10",
    "train.seed=0",
]


def short_run(root: Path) -> Path:
    """Train SHORT_RUN into ``root / "run"``; returns the run directory."""
    cfg = config.load(None, SHORT_RUN)
    return runner.train(cfg, root / "run", quiet=True)

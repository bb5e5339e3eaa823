"""agent.critic_channels / critic_hidden: the critic's widths, counted by hand."""

import jax
import numpy as np
import pytest

from bac import build
from bac.base import config
from bac.rl.critic import make_critic


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def test_narrow_critic_has_the_parameters_counted_by_hand():
    cfg = config.from_dict({"agent": {"critic_channels": [8, 16, 16], "critic_hidden": [64]}})
    _, critic = build.build_networks(cfg)
    params = critic.init(jax.random.PRNGKey(0))
    # 32 -> (32-4)/2+1 = 15 -> (15-4)/2+1 = 6 -> (6-3)/2+1 = 2 -> 2x2 max-pool -> 1x1x16
    convs = (4 * 4 * 1 * 8 + 8) + (4 * 4 * 8 * 16 + 16) + (3 * 3 * 16 * 16 + 16)
    dense = (16 * 64 + 64) + (64 * 1 + 1)
    assert _count(params) == convs + dense
    value, _ = critic.apply(params, np.zeros((5, 32, 32, 1), np.float32))
    assert value.shape == (5,)


def test_default_critic_is_the_authors():
    _, critic = build.build_networks(config.from_dict({}))
    params = critic.init(jax.random.PRNGKey(0))
    convs = (4 * 4 * 1 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64)
    dense = (64 * 400 + 400) + (400 * 200 + 200) + (200 * 1 + 1)
    assert _count(params) == convs + dense


def test_critic_channels_must_be_three_widths():
    with pytest.raises(ValueError, match="3 convs"):
        make_critic("det", channels=(8, 16))

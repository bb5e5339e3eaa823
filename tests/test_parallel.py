"""Data-parallel training (bac.base.parallel): D simulated CPU devices give the single-device
result.

The equivalence run happens in a subprocess, because the host-platform device count is fixed
when JAX starts (``XLA_FLAGS=--xla_force_host_platform_device_count=4``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bac.base import config, parallel
from bac.base.errors import UserError

# A tiny Bayes run: empty room, no map, 16 beams, narrow actor and critic, 3 updates of 8 envs x
# 8 steps (placement is plumbing: the network size does not matter to it).
TINY = [
    "env.name=empty", "env.max_steps=20", "env.mapping=false", "env.lidar_beams=16",
    "env.physics=kinematic",
    "agent.kind=bayes", "agent.actor_channels=[2,2,2,2,2,2,2,4,4,4]",
    "agent.critic_channels=[4,4,4]", "agent.critic_hidden=[8]", "agent.rollout_steps=8",
    "train.num_envs=8", "train.total_env_steps=192", "train.checkpoint_every_updates=3",
    "log.every_updates=3", "log.mcap=false", "train.seed=3",
]

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from bac import runner
    from bac.base import config, parallel
    from bac.base.errors import UserError
    overrides, out = json.loads(sys.argv[1]), sys.argv[2]
    report = {"device_count": jax.device_count(), "mesh_all": parallel.make_mesh(0).size}
    try:
        parallel.make_mesh(0, num_envs=6)
        report["uneven"] = "accepted"
    except UserError as e:
        report["uneven"] = str(e)
    cfg = config.load(None, overrides + ["train.devices=1"])
    runner.train(cfg, f"{out}/devices-1", quiet=True)
    # two seeds mapped one after another (CPU's default loop), each sharded over 4 devices: the
    # first is the one-device run of the same seed
    cfg = config.load(None, overrides + ["train.devices=4", "train.seeds=2",
                                         "train.seeds_loop=map"])
    runner.train(cfg, f"{out}/seeds-2-map", quiet=True)
    print(json.dumps(report))
""")


def _final_checkpoint(run_dir: Path):
    ckpts = sorted((run_dir / "checkpoints").glob("ckpt-*.json"))
    meta = json.loads(ckpts[-1].read_text())
    arrays = dict(np.load(ckpts[-1].with_suffix(".npz"), allow_pickle=False))
    return meta, arrays


@pytest.mark.slow
def test_four_devices_equal_one(tmp_path):
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
           + " --xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(TINY), str(tmp_path)],
                          capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["device_count"] == report["mesh_all"] == 4  # every device by default
    assert "does not split evenly over 4 devices" in report["uneven"]

    meta1, one = _final_checkpoint(tmp_path / "devices-1")
    meta4, four = _final_checkpoint(tmp_path / "seeds-2-map" / "seed-3")
    _, other = _final_checkpoint(tmp_path / "seeds-2-map" / "seed-4")
    assert (meta1["devices"], meta4["devices"]) == (1, 4)
    assert meta1["step"] == meta4["step"] == 3
    assert set(one) == set(four)
    params = [k for k in one if "params" in k]
    assert params, sorted(one)
    for name in one:
        a, b = one[name], four[name]
        if np.issubdtype(a.dtype, np.floating):
            # Same N envs and keys; only the order of the cross-device sums differs.
            np.testing.assert_allclose(b, a, rtol=2e-4, atol=1e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(b, a, err_msg=name)
    # Optimiser moments are non-zero, so both runs really took gradient steps, and the second
    # seed is another run.
    assert any(np.abs(v).sum() > 0 for k, v in one.items() if "opt" in k and "mu" in k)
    assert any(not np.array_equal(four[k], other[k]) for k in params)


def test_mesh_rejects_more_devices_than_exist():
    import jax

    with pytest.raises(UserError, match="only"):
        parallel.make_mesh(jax.device_count() + 1)


def test_placement_keys_do_not_change_the_config_hash():
    a = config.load(None, [])
    b = config.load(None, ["train.devices=2", "train.coordinator_address='10.0.0.1:1234'",
                           "train.num_processes=2", "train.process_id=1"])
    assert config.config_hash(a) == config.config_hash(b)
    with pytest.raises(UserError, match="train.devices"):
        config.load(None, ["train.devices=-1"])


def test_distributed_needs_a_valid_process_pair():
    with pytest.raises(UserError, match="num_processes"):
        parallel.initialize_distributed("127.0.0.1:9999", num_processes=2, process_id=5)
    if "BAC_COORDINATOR_ADDRESS" not in os.environ:
        assert parallel.initialize_distributed("", 0, -1) is False

"""Several devices on CPU: the sharded run equals the single-device run, a 4-seed sweep puts one
seed per device, and bad device counts fail clearly. The JAX parts run in a subprocess with 4 host
devices (tests/_sharded_ppo.py), so the rest of the suite keeps its single CPU device."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import pytest

from mjxlab import parallel
from mjxlab.config import ConfigError

SCRIPT = Path(__file__).parent / "_sharded_ppo.py"


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path_factory.mktemp("sharded"))],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_env_batch_split_over_four_devices_matches_one_device(four_devices):
    r = four_devices
    assert r["devices"] == 4 and r["global_update"] == 2
    assert r["global_env_shards"] == [4, 4, 4, 4]  # 16 envs, a quarter on each device
    assert r["global_max_diff"] < 1e-5  # params, optimiser, stats, env state: float tolerance


def test_four_seed_sweep_puts_one_seed_per_device(four_devices):
    r = four_devices
    assert r["sweep_param_spec"] == "P('seed',)" and r["sweep_param_devices"] == 4
    assert r["sweep_param_rows"] == [[0, 1], [1, 2], [2, 3], [3, 4]]  # parameters: seed i on device i
    assert r["sweep_env_rows"] == [[0, 1], [1, 2], [2, 3], [3, 4]]  # and that seed's whole env batch
    assert r["sweep_seed0_vs_single_max_diff"] < 1e-6  # seeds stay independent: seed 0 as trained alone


def test_per_env_minibatches_keep_rollouts_on_their_device(four_devices):
    r = four_devices
    assert r["per_env_mesh"] == {"seed": 2, "env": 2}
    assert r["per_env_max_diff"] < 1e-5
    # only per-seed scalars are gathered (the rollout here is 2 seeds x 16 envs x 4 steps); the
    # gradients are all-reduced by the compiler
    assert r["per_env_largest_data_movement"] <= 2


def test_bad_device_counts_name_the_key_and_the_fix(four_devices):
    too_many, uneven = four_devices["errors"]["too_many"], four_devices["errors"]["uneven"]
    assert "loop.devices=5" in too_many and "JAX sees 4 cpu device(s)" in too_many and "loop.devices=0" in too_many
    assert "ppo.num_envs=10" in uneven and "1x4" in uneven and "multiple of 4" in uneven


@pytest.mark.parametrize("devices,seeds,envs,shape", [(1, 1, 8, (1, 1)), (4, 1, 8, (1, 4)), (4, 4, 8, (4, 1)),
                                                      (4, 2, 8, (2, 2)), (4, 3, 8, (1, 4)), (8, 12, 8, (4, 2))])
def test_mesh_spreads_seeds_first_then_envs(devices, seeds, envs, shape):
    assert parallel.mesh_shape(devices, seeds, envs) == shape


def test_sharding_hints_are_identities_without_a_mesh():
    x = jnp.ones((4, 8))
    assert parallel.shard_env_axis(x, 1) is x


def test_distributed_start_is_opt_in_and_checks_its_variables():
    assert parallel.initialize_distributed({}) is False  # the default: one process
    with pytest.raises(ConfigError, match="MJXLAB_NUM_PROCESSES, MJXLAB_PROCESS_ID"):
        parallel.initialize_distributed({"MJXLAB_COORDINATOR": "10.0.0.1:1234"})
    with pytest.raises(ConfigError, match="must be integers"):
        parallel.initialize_distributed({"MJXLAB_COORDINATOR": "10.0.0.1:1234", "MJXLAB_NUM_PROCESSES": "two", "MJXLAB_PROCESS_ID": "0"})

"""Run by tests/test_parallel.py in a subprocess with 4 host CPU devices (XLA_FLAGS must be set
before JAX starts, and the rest of the suite keeps its single device). Prints one JSON line.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/_sharded_ppo.py OUT_DIR
"""

import json
import math
import re
import time
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from test_ppo import Net, _ToyEnv  # noqa: E402

from mjxlab import config as config_lib  # noqa: E402
from mjxlab.rl import ppo  # noqa: E402
from mjxlab.run import loop as loop_lib  # noqa: E402
from mjxlab.run.rundir import RunDir  # noqa: E402

NUM_ENVS = 16
# e.g. "%all-gather.3 = f32[2,16]{1,0} all-gather(": the op and its output shape
COLLECTIVE = re.compile(r"= (\w+)\[([\d,]*)\]\S* (all-gather|all-to-all|collective-permute|reduce-scatter)(-start)?\(")


def make(split: str) -> ppo.PPO:
    cfg = ppo.PPOConfig(num_envs=NUM_ENVS, unroll_length=4, num_minibatches=2, num_epochs=2, total_env_steps=NUM_ENVS * 4 * 2,
                        updates_per_chunk=2, minibatch_split=split)
    return ppo.make_train(cfg, _ToyEnv(NUM_ENVS), Net())


def train(fns: ppo.PPO, out: Path, name: str, devices: int, num_seeds: int) -> ppo.TrainState:
    loop = loop_lib.LoopConfig(num_seeds=num_seeds, devices=devices, eval_every_chunks=0, checkpoint_every_chunks=100, progress_bar=False)
    state, _ = loop_lib.train_ppo(fns, loop, RunDir.create(out, name, loop))
    return state


def max_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def shard_rows(x: jax.Array) -> list[list[int]]:
    """Per device: the [start, stop) of the leading (seed) axis it holds."""
    return sorted([s.index[0].start or 0, s.index[0].stop or x.shape[0]] for s in x.addressable_shards)


def main(out: Path) -> dict:
    result: dict = {"devices": jax.device_count()}
    learner = ("params", "opt_state", "obs_stats", "return_stats", "running_return", "rng", "update")

    started = time.time()
    # 1. one seed, the default (global) split: 4 devices split its env batch; same numbers as 1 device
    fns = make("global")
    one = train(fns, out, "global-1", devices=1, num_seeds=1)
    four = train(fns, out, "global-4", devices=4, num_seeds=1)
    result["global_max_diff"] = max_difference([getattr(one, k) for k in learner] + [one.env_state.obs],
                                               [getattr(four, k) for k in learner] + [four.env_state.obs])
    result["global_env_shards"] = sorted(s.data.shape[1] for s in four.env_state.obs.addressable_shards)
    result["global_update"] = int(four.update[0])

    # 2. four seeds on four devices: one seed per device, seed 0 the same as the one-seed run above
    sweep = train(fns, out, "sweep-4", devices=4, num_seeds=4)
    kernel = sweep.params["params"]["Dense_0"]["kernel"]
    result["sweep_param_spec"] = str(kernel.sharding.spec)
    result["sweep_param_rows"] = shard_rows(kernel)
    result["sweep_param_devices"] = len({s.device for s in kernel.addressable_shards})
    result["sweep_env_rows"] = shard_rows(sweep.env_state.obs)
    result["sweep_seed0_vs_single_max_diff"] = max_difference(jax.tree.map(lambda x: x[:1], sweep.params), one.params)

    # 3. the per-env split on a 2x2 mesh (2 seeds x env batch in halves): same numbers as 1 device,
    # and no rollout data moves between devices (only reductions, and per-seed metrics gathered)
    fns = make("per_env")
    states = {}
    for devices in (1, 4):
        programs = loop_lib.build_programs(fns, num_seeds=2, devices=devices)
        with jax.set_mesh(programs.mesh):
            state = programs.init(loop_lib.seed_keys(0, 2))
            if devices == 4:
                result["per_env_mesh"] = {k: int(v) for k, v in programs.mesh.shape.items()}
                chunk = programs.chunk.lower(state).compile()
                moved = [math.prod(int(d) for d in m.group(2).split(",") if d) for m in COLLECTIVE.finditer(chunk.as_text())]
                result["per_env_largest_data_movement"] = max(moved, default=0)  # elements
            else:
                chunk = programs.chunk
            states[devices] = chunk(state)[0]
    result["per_env_max_diff"] = max_difference(states[1], states[4])

    result["seconds"] = time.time() - started
    # 4. bad device counts: clear errors before anything compiles
    errors = {}
    for name, devices, envs in (("too_many", 5, NUM_ENVS), ("uneven", 4, 10)):
        try:
            loop_lib.parallel.make_mesh(devices, num_seeds=1, num_envs=envs)
        except config_lib.ConfigError as err:
            errors[name] = str(err)
    result["errors"] = errors
    return result


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))

"""Several devices, one code path: a ("seed", "env") device mesh, where each part of the train state
lives on it, and the multi-host start.

mjxlab scales on JAX's own machinery. The host loop jits the PPO chunk with its inputs and outputs
placed on a `jax.sharding.Mesh`, and XLA partitions the program: the seed axis of the train state
is split over the mesh's "seed" axis, the env batch (env states, rollouts, minibatches) over its
"env" axis, parameters and optimiser state are replicated within a seed, and the all-reduce of the
gradients is the compiler's. A single device is the 1x1 mesh, so one device and eight run the same
program. Several hosts are one mesh after `jax.distributed.initialize` (`initialize_distributed`).
See docs/multi_gpu.md.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

from mjxlab.config import ConfigError

SEED_AXIS = "seed"
ENV_AXIS = "env"


# ----------------------------------------------------------------------------- mesh


def select_devices(requested: int) -> list:
    """`loop.devices`: 0 = every device JAX sees (all hosts' after `jax.distributed`), N = the first N."""
    available = jax.devices()
    if requested < 0 or requested > len(available):
        raise ConfigError(
            f"loop.devices={requested}, but JAX sees {len(available)} {available[0].platform} device(s); "
            f"set loop.devices=0 (all of them) or a count from 1 to {len(available)}"
        )
    return available[: requested or len(available)]


def mesh_shape(num_devices: int, num_seeds: int, num_envs: int) -> tuple[int, int]:
    """(seed, env) axis sizes: seeds spread over as many devices as divide evenly, envs over the rest.

    4 seeds on 4 devices: one seed per device (4x1); 1 seed on 4: the env batch split four ways
    (1x4); 2 seeds on 4: 2x2; 3 seeds on 4: 1x4 (every device runs a quarter of each seed's envs).
    """
    seed = math.gcd(num_seeds, num_devices)
    env = num_devices // seed
    if num_envs % env:
        raise ConfigError(
            f"ppo.num_envs={num_envs} does not split over {env} devices: {num_devices} device(s) and "
            f"loop.num_seeds={num_seeds} give a seed x env mesh of {seed}x{env}; make ppo.num_envs a "
            f"multiple of {env}, or change loop.devices or loop.num_seeds"
        )
    return seed, env


def make_mesh(devices: int, num_seeds: int, num_envs: int) -> Mesh:
    chosen = select_devices(devices)
    shape = mesh_shape(len(chosen), num_seeds, num_envs)
    # Auto axes: XLA propagates shardings through the program (Explicit, jax's default, would
    # type-check every intermediate's sharding instead).
    return jax.make_mesh(shape, (SEED_AXIS, ENV_AXIS), axis_types=(AxisType.Auto, AxisType.Auto), devices=chosen)


def describe(mesh: Mesh) -> str:
    seed, env = mesh.shape[SEED_AXIS], mesh.shape[ENV_AXIS]
    kind = mesh.devices.flat[0].device_kind
    hosts = f" on {jax.process_count()} hosts" if jax.process_count() > 1 else ""
    return f"{mesh.devices.size} x {kind}{hosts}, mesh seed x env = {seed} x {env}"


# ----------------------------------------------------------------------------- placement


def seed_sharded(mesh: Mesh) -> NamedSharding:
    """Leading (seed) axis split over "seed"; replicated over "env"."""
    return NamedSharding(mesh, P(SEED_AXIS))


def seed_and_env_sharded(mesh: Mesh) -> NamedSharding:
    """[seed, env, ...] leaves: seeds over "seed", the env batch over "env"."""
    return NamedSharding(mesh, P(SEED_AXIS, ENV_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def env_batch_sharding(mesh: Mesh, tree: Any, num_envs: int) -> Any:
    """Shardings for a tree of [seed, num_envs, ...] leaves (an env state); other leaves per seed."""
    def place(leaf: Any) -> NamedSharding:
        batched = len(leaf.shape) >= 2 and leaf.shape[1] == num_envs
        return seed_and_env_sharded(mesh) if batched else seed_sharded(mesh)

    return jax.tree.map(place, tree)


def shard_env_axis(x: jax.Array, axis: int) -> jax.Array:
    """Constrain dimension `axis` of `x` to the mesh's "env" axis, other dimensions replicated.

    A hint for XLA inside the jitted update (rollout batch, minibatches): it keeps the learner
    data-parallel, each device computing the loss on its part of every minibatch. It is the
    identity outside a mesh (`jax.set_mesh`) with an "env" axis, or when the size does not split.
    """
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or ENV_AXIS not in mesh.axis_names or x.shape[axis] % mesh.shape[ENV_AXIS]:
        return x
    spec = [None] * x.ndim
    spec[axis] = ENV_AXIS
    return jax.lax.with_sharding_constraint(x, P(*spec))


def place(tree: Any, shardings: Any) -> Any:
    """Host arrays (a restored checkpoint) onto their shardings; on several hosts every process
    passes the same global values and keeps the shards of its own devices."""
    def put(x: Any, sharding: NamedSharding) -> jax.Array:
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree, shardings)


def to_host(tree: Any) -> Any:
    """numpy copies of (possibly sharded) arrays, whole on every host."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def host_readable(tree: Any) -> Any:
    """`tree` itself on one host (sharded computations keep running sharded), its host copy on
    several (a process cannot read other hosts' shards)."""
    return tree if jax.process_count() == 1 else to_host(tree)


# ----------------------------------------------------------------------------- several hosts

COORDINATOR_VARS = ("MJXLAB_COORDINATOR", "MJXLAB_NUM_PROCESSES", "MJXLAB_PROCESS_ID")


def initialize_distributed(environ: dict | None = None) -> bool:
    """Start `jax.distributed` when the environment asks for it; True if it did.

    MJXLAB_COORDINATOR=host:port with MJXLAB_NUM_PROCESSES and MJXLAB_PROCESS_ID: explicit, any
    launcher. MJXLAB_DISTRIBUTED=1: let JAX detect the cluster (SLURM `srun`, Open MPI, ...).
    Neither (the default): one process, nothing to start. Must run before JAX touches a device.
    """
    env = os.environ if environ is None else environ
    if jax.distributed.is_initialized():
        return True
    if env.get("MJXLAB_COORDINATOR"):
        missing = [v for v in COORDINATOR_VARS[1:] if not env.get(v)]
        if missing:
            raise ConfigError(f"MJXLAB_COORDINATOR is set but {', '.join(missing)} is not: set all of {', '.join(COORDINATOR_VARS)} (docs/multi_gpu.md)")
        try:
            num_processes, process_id = int(env["MJXLAB_NUM_PROCESSES"]), int(env["MJXLAB_PROCESS_ID"])
        except ValueError:
            raise ConfigError("MJXLAB_NUM_PROCESSES and MJXLAB_PROCESS_ID must be integers") from None
        jax.distributed.initialize(env["MJXLAB_COORDINATOR"], num_processes, process_id)
        return True
    if env.get("MJXLAB_DISTRIBUTED", "0") not in ("", "0"):
        jax.distributed.initialize()
        return True
    return False


def is_primary() -> bool:
    """The process that writes the run directory's files (metrics, plots, eval reports)."""
    return jax.process_index() == 0


def agree_on_path(path: Path | None) -> Path:
    """The primary process's `path`, on every process (run directories carry a timestamp)."""
    if jax.process_count() == 1:
        assert path is not None
        return path
    from jax.experimental import multihost_utils

    size = 4096
    encoded = np.zeros(size, np.uint8)
    if is_primary():
        raw = str(path).encode()
        encoded[: len(raw)] = np.frombuffer(raw, np.uint8)
    shared = np.asarray(multihost_utils.broadcast_one_to_all(encoded))
    return Path(bytes(shared[shared != 0]).decode())

"""The host loop: jitted chunks of K PPO updates (seeds vmapped inside), then log, eval, checkpoint.

Everything that can be lost survives: metrics are flushed per row, a checkpoint is complete on
disk before training continues, Ctrl-C saves one last checkpoint, and a non-finite update stops
the run with the last good checkpoint untouched.

The chunk runs on a ("seed", "env") device mesh (`mjxlab.parallel`, `loop.devices`): the state's
seed axis and env batch are sharded over it and XLA partitions the update. One device is the 1x1
mesh of the same program.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from mjxlab import parallel
from mjxlab.rl import ppo as ppo_lib
from mjxlab.run.checkpoint import Checkpointer
from mjxlab.run.rundir import MetricsLogger, RunDir


class NonFiniteError(RuntimeError):
    """Training produced NaN/Inf; the message names the update and the checkpoint kept."""


@dataclass(frozen=True)
class LoopConfig:
    seed: int = 0
    num_seeds: int = 1  # seeds trained together in one vmapped program (`mjxlab sweep`)
    # devices to train on: 0 = every device JAX sees (all hosts' under jax.distributed), N = the
    # first N. Seeds spread over them first, then each seed's env batch (docs/multi_gpu.md).
    devices: int = 0
    eval_every_chunks: int = 10  # 0: only at the end
    checkpoint_every_chunks: int = 5
    max_to_keep: int = 3
    progress_bar: bool = True
    time_limit_s: float = 0.0  # stop (eval, checkpoint, plots as at the end) after the chunk that passes it; 0: none


# What a checkpoint holds: the learner, not the (re-creatable, large) env batch.
LEARNER_FIELDS = ("params", "opt_state", "obs_stats", "return_stats", "running_return", "rng", "update")


def learner_state(state: ppo_lib.TrainState) -> dict:
    return {k: getattr(state, k) for k in LEARNER_FIELDS}


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + num_seeds))


def state_sharding(mesh: Mesh, state: ppo_lib.TrainState, num_envs: int) -> ppo_lib.TrainState:
    """Where each leaf of a [seed, ...] train state lives: everything split over seeds; the env
    batch (env states, running returns) also over envs; parameters replicated within a seed."""
    per_seed = jax.tree.map(lambda _: parallel.seed_sharded(mesh), state)
    return per_seed.replace(env_state=parallel.env_batch_sharding(mesh, state.env_state, num_envs),
                            running_return=parallel.seed_and_env_sharded(mesh))


class Programs(NamedTuple):
    """The jitted, mesh-placed functions of one training run."""

    mesh: Mesh
    sharding: ppo_lib.TrainState  # of the state
    init: Callable[[jax.Array], ppo_lib.TrainState]  # [seeds] keys -> state
    chunk: Callable[[ppo_lib.TrainState], tuple[ppo_lib.TrainState, dict]]  # K updates of every seed


def build_programs(ppo: ppo_lib.PPO, num_seeds: int, devices: int) -> Programs:
    """`ppo.init` and `ppo.update_chunk` vmapped over seeds and jitted onto the mesh of `devices`.

    Call them inside `jax.set_mesh(programs.mesh)`: the sharding hints of the update read it.
    Metrics come back replicated (small, readable on every host).
    """
    mesh = parallel.make_mesh(devices, num_seeds, ppo.num_envs)
    init = jax.vmap(ppo.init, spmd_axis_name=parallel.SEED_AXIS)
    sharding = state_sharding(mesh, jax.eval_shape(init, seed_keys(0, num_seeds)), ppo.num_envs)
    chunk = jax.vmap(ppo.update_chunk, spmd_axis_name=parallel.SEED_AXIS)
    return Programs(
        mesh=mesh,
        sharding=sharding,
        init=jax.jit(init, out_shardings=sharding),
        chunk=jax.jit(chunk, in_shardings=(sharding,), out_shardings=(sharding, parallel.replicated(mesh))),
    )


def updates_done(state: ppo_lib.TrainState) -> int:
    return int(parallel.to_host(state.update)[0])


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[status]}"),
                   TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
    bar.start()
    return bar, bar.add_task("train", total=total, status="")


def train_ppo(
    ppo: ppo_lib.PPO,
    loop: LoopConfig,
    run: RunDir,
    evaluate: Callable[[Any, int], dict] | None = None,
    resume: bool = False,
    meta: dict | None = None,
) -> tuple[ppo_lib.TrainState, dict]:
    """Train `loop.num_seeds` seeds of `ppo` in one program; returns the final state and summary.

    `evaluate(state, chunk_index) -> metrics` runs on the host between chunks (it may jit).
    """
    programs = build_programs(ppo, loop.num_seeds, loop.devices)
    with jax.set_mesh(programs.mesh):
        return _train(ppo, programs, loop, run, evaluate, resume, meta)


def _train(ppo: ppo_lib.PPO, programs: Programs, loop: LoopConfig, run: RunDir, evaluate: Callable[[Any, int], dict] | None,
           resume: bool, meta: dict | None) -> tuple[ppo_lib.TrainState, dict]:
    chunk = programs.chunk
    checkpointer = Checkpointer(run.checkpoints, loop.max_to_keep)
    t0 = time.time()
    state = programs.init(seed_keys(loop.seed, loop.num_seeds))
    if programs.mesh.devices.size > 1:
        print(f"devices: {parallel.describe(programs.mesh)}")
    wall_offset = 0.0
    if resume and checkpointer.latest_step() is not None:
        restored, ckpt_meta = checkpointer.restore(learner_state(state))
        state = state.replace(**parallel.place(restored, learner_state(programs.sharding)))
        wall_offset = float(ckpt_meta.get("wall_clock_s", 0.0))
        step = updates_done(state)
        if parallel.is_primary():
            run.truncate_metrics(after_update=step)  # rows logged after that checkpoint are redone
        print(f"resumed from {run.checkpoints} at update {step} (env steps {step * ppo.steps_per_update:,})")
    elif resume and parallel.is_primary():
        run.truncate_metrics(after_update=-1)  # stopped before its first checkpoint: start over, rows too
    logger = MetricsLogger(run, enabled=parallel.is_primary())
    total_chunks = -(-ppo.num_updates // ppo.updates_per_chunk)
    done_chunks = updates_done(state) // ppo.updates_per_chunk
    bar = _progress(total_chunks, loop.progress_bar)
    if bar:
        bar[0].update(bar[1], completed=done_chunks)
    started = time.time()
    summary: dict = {}
    last_saved = None

    def env_steps() -> int:
        return updates_done(state) * ppo.steps_per_update * loop.num_seeds

    def save(reason: str) -> None:
        nonlocal last_saved
        step = updates_done(state)
        if last_saved == step:
            return
        checkpointer.save(step, parallel.to_host(learner_state(state)), {"reason": reason, "env_steps": env_steps(), "wall_clock_s": wall_offset + time.time() - started, **(meta or {})})
        last_saved = step

    try:
        if evaluate is not None and loop.eval_every_chunks and done_chunks == 0:  # the untrained policy: every curve's baseline
            logger.log(0, {"update": 0, "wall_clock_s": 0.0, **evaluate(state, -1)})
        for chunk_index in range(done_chunks, total_chunks):
            new_state, metrics = chunk(state)
            metrics = jax.tree.map(np.asarray, metrics)
            if not bool(np.all(metrics["ppo/finite"])) or not all(np.all(np.isfinite(v)) for k, v in metrics.items() if k.startswith("ppo/") and v.dtype.kind == "f"):
                bad = sorted(k for k, v in metrics.items() if v.dtype.kind == "f" and not np.all(np.isfinite(v)))
                kept = checkpointer.latest_step()
                raise NonFiniteError(
                    f"non-finite values after update {updates_done(new_state)} (in {', '.join(bad) or 'params'}); "
                    f"training stopped, nothing of this chunk was saved; last good checkpoint: "
                    f"{run.checkpoints / str(kept) if kept is not None else 'none yet'}. Lower ppo.learning_rate or check the reward scale."
                )
            state = new_state
            row = {k: float(np.mean(v)) for k, v in metrics.items() if k != "ppo/finite"}
            row["wall_clock_s"] = wall_offset + time.time() - started
            row["update"] = updates_done(state)
            out_of_time = bool(loop.time_limit_s) and wall_offset + time.time() - started >= loop.time_limit_s
            is_last = chunk_index == total_chunks - 1 or out_of_time
            if evaluate is not None and (is_last or (loop.eval_every_chunks and (chunk_index + 1) % loop.eval_every_chunks == 0)):
                row.update(evaluate(state, chunk_index))
            logger.log(env_steps(), row)
            summary = row
            if bar:
                bar[0].update(bar[1], advance=1, status=f"steps {env_steps():,}  progress {row.get('train/progress', float('nan')):.2f}")
            if is_last or (chunk_index + 1) % loop.checkpoint_every_chunks == 0:
                save("periodic" if not is_last else "final")
            if out_of_time:
                summary["stopped_at_time_limit_s"] = loop.time_limit_s
                print(f"time limit of {loop.time_limit_s:.0f} s reached after update {updates_done(state)} "
                      f"({env_steps():,} env steps); stopping as at the end")
                break
    except KeyboardInterrupt:
        save("interrupted")
        print(f"\ninterrupted: checkpoint saved at update {updates_done(state)}; resume with `mjxlab train --resume {run.path}`")
        raise
    finally:
        if bar:
            bar[0].stop()
        logger.close()
        checkpointer.close()
    summary["train_wall_clock_s"] = wall_offset + time.time() - started
    summary["total_wall_clock_s"] = time.time() - t0
    return state, summary

"""The one host loop of every job: jitted chunks, then log, evaluate, checkpoint; and PPO on it.

`run_loop(trainable, loop_cfg, run, evaluate)` trains anything a `Trainable` describes (PPO's
seeds vmapped over an env batch, ACT's behaviour cloning, a field-graph phase): it runs one
jitted chunk at a time, logs a metrics row per chunk under the job's step unit (`env_steps`,
`optimizer_steps`, ...), evaluates and checkpoints every few chunks, and shows its progress.

Everything that can be lost survives: metrics are flushed per row, a checkpoint is complete on
disk before training continues, Ctrl-C saves one last checkpoint, a time limit stops the run as
at its end, and a non-finite chunk stops the run with the last good checkpoint untouched.
`resume=True` continues from the newest checkpoint and drops the rows logged after it.

`train_ppo` is PPO's adapter: the chunk runs on a ("seed", "env") device mesh (`mjxlab.parallel`,
`loop.devices`): the state's seed axis and env batch are sharded over it and XLA partitions the
update. One device is the 1x1 mesh of the same program.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from mjxlab import parallel
from mjxlab.rl import ppo as ppo_lib
from mjxlab.run.checkpoint import BEST, Checkpointer
from mjxlab.run.rundir import MetricsLogger, RunDir


class NonFiniteError(RuntimeError):
    """Training produced NaN/Inf; the message names the step and the checkpoint kept."""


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
    progress_bar: bool = True  # a bar on a terminal, a line every progress_every_s otherwise; false: quiet
    progress_every_s: float = 30.0
    # stop (eval, checkpoint, plots as at the end) after the chunk that passes it; 0: none. It counts the run's wall
    # clock across resumes: a run it stopped resumes with nothing to train (raise it in RUN/config.yaml to go on)
    time_limit_s: float = 0.0
    # keep the checkpoint of the best evaluation in checkpoints/best (`--checkpoint best`); "" = none
    best_metric: str = ""
    best_mode: str = "max"  # max | min


def nonfinite_metrics(metrics: dict) -> list[str]:
    """The float metrics holding NaN or Inf (the default finite check of a trainable)."""
    return sorted(k for k, v in metrics.items() if np.asarray(v).dtype.kind == "f" and not np.all(np.isfinite(v)))


def no_counters(state: Any) -> dict:
    return {}


class Trainable(NamedTuple):
    """What the host loop trains: a state and pure functions over it, counted in one step unit.

    `chunk` is jitted (it may vmap seeds, scan updates, shard over devices); `steps` reads the
    state's count in `step_unit` on the host: it numbers checkpoints and metrics rows, and the
    loop runs until it reaches `total_steps`, `chunk_steps` per chunk. A checkpoint holds
    `checkpoint_tree(state)`; `restore(state, tree)` puts one back into a fresh state.
    """

    init: Callable[[], Any]
    chunk: Callable[[Any], tuple[Any, dict]]
    steps: Callable[[Any], int]
    total_steps: int
    chunk_steps: int
    step_unit: str  # env_steps | optimizer_steps | samples | ...
    checkpoint_tree: Callable[[Any], Any]
    restore: Callable[[Any, Any], Any]
    nonfinite: Callable[[dict], list[str]] = nonfinite_metrics  # names of the metrics that are not finite
    counters: Callable[[Any], dict] = no_counters  # more host counters for each row (PPO: its update)
    phase: str = ""  # a run trained in phases: each one loop, rows tagged, checkpoints in checkpoints/<phase>
    advice: str = ""  # what to try after a non-finite chunk


def checkpoint_dir(run: RunDir, phase: str = "") -> Path:
    return run.checkpoints / phase if phase else run.checkpoints


def _row_of(metrics: dict) -> dict:
    """Chunk metrics -> one row: numbers averaged (over seeds), flags and non-numbers dropped."""
    return {k: float(np.mean(v)) for k, v in metrics.items() if np.asarray(v).dtype.kind in "fiu"}


class Progress:
    """A rich bar on a terminal; elsewhere one line per `every_s` seconds (and at the end)."""

    def __init__(self, label: str, unit: str, start: int, total: int, enabled: bool, every_s: float, now: int):
        self.label, self.unit, self.start, self.total = label, unit, start, total
        self.enabled, self.every_s = enabled and parallel.is_primary(), every_s
        self.bar = None
        self.last_line = 0.0
        self.rate_from: tuple[float, int] | None = None  # (time, steps) when the first chunk returned
        self.latest_eval = ""  # shown until the next evaluation
        if not self.enabled:
            return
        if sys.stdout.isatty():
            from rich.progress import BarColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.bar = RichProgress(TextColumn(f"[bold]{label}"), BarColumn(), TextColumn(f"{{task.completed:,.0f}}/{{task.total:,.0f}} {unit}"),
                                    TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
            self.bar.start()
            self.task = self.bar.add_task(label, total=total - start, completed=now - start, status="compiling the first chunk ...")
        else:
            print(f"{label}: {now:,}/{total:,} {unit}; compiling the first chunk ...", flush=True)

    def update(self, steps: int, row: dict, latest_eval: str, final: bool) -> None:
        if not self.enabled:
            return
        now = time.time()
        if self.rate_from is None:
            self.rate_from = (now, steps)
        t0, s0 = self.rate_from
        rate = (steps - s0) / (now - t0) if now > t0 and steps > s0 else float("nan")
        self.latest_eval = latest_eval or self.latest_eval
        status = (f"{rate:,.1f} {self.unit}/s" if np.isfinite(rate) else f"? {self.unit}/s (the first chunk compiled)") + (
            f"  eval: {self.latest_eval}" if self.latest_eval else "")
        if self.bar is not None:
            self.bar.update(self.task, completed=steps - self.start, status=status)
            return
        if final or now - self.last_line >= self.every_s:
            self.last_line = now
            eta = (self.total - steps) / rate if rate > 0 else float("nan")
            eta_text = "done" if steps >= self.total else f"ETA {eta:,.0f} s" if np.isfinite(eta) else "ETA ?"
            counter = f"update {int(row['update']):,}, " if "update" in row else ""
            print(f"{self.label}: {counter}{steps:,}/{self.total:,} {self.unit} ({100 * (steps - self.start) / max(self.total - self.start, 1):.0f}%), "
                  f"{status}, {eta_text}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _eval_text(row: dict, metric: str) -> str:
    """The latest eval figure for the progress line: the best metric, else the first eval/ key."""
    keys = [metric] if metric in row else [k for k in row if "eval/" in k and isinstance(row[k], float)][:1]
    return "  ".join(f"{k.split('/', 1)[-1] if k.startswith('eval/') else k} {row[k]:.3g}" for k in keys)


def run_loop(
    trainable: Trainable,
    loop: LoopConfig,
    run: RunDir,
    evaluate: Callable[[Any, int], dict] | None = None,
    resume: bool = False,
    meta: dict | None = None,
) -> tuple[Any, dict]:
    """Train `trainable` to its `total_steps`; returns the final state and a summary (the last row).

    `evaluate(state, chunk_index) -> metrics` runs on the host between chunks (it may jit):
    before the first chunk (chunk_index -1, every curve's baseline), every
    `loop.eval_every_chunks` chunks and after the last. A resumed run that had finished (its
    steps, or its `loop.time_limit_s` of wall clock) trains nothing and evaluates its final state
    once, into the summary.
    """
    t = trainable
    unit, label = t.step_unit, t.phase or "train"
    directory = checkpoint_dir(run, t.phase)
    checkpointer = Checkpointer(directory, loop.max_to_keep)
    best_keeper = Checkpointer(directory / BEST, max_to_keep=1) if loop.best_metric else None
    t0 = time.time()
    state = t.init()
    start = t.steps(state)
    wall_offset, restored, best = 0.0, False, None
    if resume and checkpointer.latest_step() is not None:
        tree, ckpt_meta = checkpointer.restore(t.checkpoint_tree(state))
        state = t.restore(state, tree)
        wall_offset, restored = float(ckpt_meta.get("wall_clock_s", 0.0)), True
        if parallel.is_primary():
            run.truncate_metrics(unit, after=t.steps(state), phase=t.phase)  # rows logged after that checkpoint are redone
        counters = ", ".join(f"{k} {v}" for k, v in t.counters(state).items())
        print(f"{label}: resumed from {directory} at {unit} {t.steps(state)}" + (f" ({counters})" if counters else ""))
    elif resume and parallel.is_primary():
        run.truncate_metrics(unit, after=start - 1, phase=t.phase)  # stopped before its first checkpoint: start over, rows too
    best = best_keeper.meta().get("best_value") if best_keeper is not None else None
    step = start_step = t.steps(state)  # the host's count, read once per chunk
    logger = MetricsLogger(run, step_unit=unit, enabled=parallel.is_primary())
    if restored and "row" in ckpt_meta and not any(r.get(unit) == step and r.get("phase", "") == t.phase for r in run.read_metrics()):
        logger.log(step, ckpt_meta["row"])  # killed between the checkpoint and its row: the row is put back
    total_chunks = -(-(t.total_steps - start) // t.chunk_steps)
    done_chunks = -(-(step - start) // t.chunk_steps)
    progress = Progress(label, unit, start, t.total_steps, loop.progress_bar and step < t.total_steps, loop.progress_every_s, now=step)
    started = time.time()
    summary: dict = {}
    last_saved = checkpointer.latest_step() if restored else None
    tagged = {"phase": t.phase} if t.phase else {}

    def wall_clock() -> float:
        return wall_offset + time.time() - started

    def save(reason: str, row: dict | None = None) -> None:
        nonlocal last_saved
        if last_saved != step:
            # the chunk's row goes with its checkpoint: a kill before the row reaches metrics.jsonl loses nothing
            checkpointer.save(step, t.checkpoint_tree(state), {"reason": reason, unit: step, "wall_clock_s": wall_clock(),
                                                               **({"row": row} if row else {}), **(meta or {})})
            last_saved = step

    def keep_if_best(row: dict) -> None:
        nonlocal best
        value = row.get(loop.best_metric)
        if best_keeper is None or not isinstance(value, float) or not np.isfinite(value):
            return
        if best is None or (value > best if loop.best_mode == "max" else value < best):
            best = value
            best_keeper.save(step, t.checkpoint_tree(state), {"reason": "best", unit: step, "best_metric": loop.best_metric,
                                                              "best_value": value, "wall_clock_s": wall_clock(), **(meta or {})})

    try:
        if evaluate is not None and loop.eval_every_chunks and not restored and done_chunks == 0:
            row = {**tagged, **t.counters(state), "wall_clock_s": 0.0, **evaluate(state, -1)}
            logger.log(start, row)
            keep_if_best(row)
            progress.latest_eval = _eval_text(row, loop.best_metric) + " (untrained)"
        chunk_index = done_chunks
        # the time limit counts the run's whole wall clock, resumes included: a run it stopped trains no further
        limit_reached_before = restored and bool(loop.time_limit_s) and wall_offset >= loop.time_limit_s
        if limit_reached_before and step < t.total_steps:
            print(f"{label}: stopped at its time limit of {loop.time_limit_s:.0f} s before ({wall_offset:.0f} s trained); "
                  f"nothing to train, the last checkpoint is evaluated")
        while step < t.total_steps and not limit_reached_before:
            new_state, metrics = t.chunk(state)
            metrics = jax.tree.map(np.asarray, metrics)
            bad = t.nonfinite(metrics)
            if bad:
                kept = checkpointer.latest_step()
                raise NonFiniteError(
                    f"{label}: non-finite values after {unit} {t.steps(new_state):,} (in {', '.join(bad)}); "
                    f"training stopped, nothing of this chunk was saved; last good checkpoint: "
                    f"{directory / str(kept) if kept is not None else 'none yet'}." + (f" {t.advice}" if t.advice else "")
                )
            state, step = new_state, t.steps(new_state)
            row = {**tagged, **_row_of(metrics), **t.counters(state), "wall_clock_s": wall_clock()}
            if restored and chunk_index == done_chunks:
                # the env batch is not checkpointed: after a resume the training episodes start afresh, and the
                # first to end are the short ones (departures), so train/... reads low until full episodes end again
                row["resumed_from"] = start_step
            out_of_time = bool(loop.time_limit_s) and wall_clock() >= loop.time_limit_s
            is_last = step >= t.total_steps or out_of_time
            # saved before the evaluation: a long final evaluation cut by a hard kill loses no training
            if is_last or (chunk_index + 1) % loop.checkpoint_every_chunks == 0:
                save("final" if is_last else "periodic", row)
            if evaluate is not None and (is_last or (loop.eval_every_chunks and (chunk_index + 1) % loop.eval_every_chunks == 0)):
                row.update(evaluate(state, chunk_index))
                keep_if_best(row)
            logger.log(step, row)
            summary = {unit: step, **row}
            progress.update(step, row, _eval_text(row, loop.best_metric), is_last)
            chunk_index += 1
            if out_of_time:
                summary["stopped_at_time_limit_s"] = loop.time_limit_s
                print(f"{label}: time limit of {loop.time_limit_s:.0f} s reached at {unit} {step:,}; stopping as at the end")
                break
        if not summary:  # finished before: nothing trained, the final state evaluated once
            summary = {unit: step, **tagged, **t.counters(state), **(evaluate(state, total_chunks - 1) if evaluate else {})}
            if limit_reached_before:
                summary["stopped_at_time_limit_s"] = loop.time_limit_s
    except KeyboardInterrupt:
        save("interrupted")
        print(f"\ninterrupted: checkpoint saved at {unit} {step:,}; resume with `mjxlab train --resume {run.path}`")
        raise
    finally:
        progress.close()
        logger.close()
        checkpointer.close()
        if best_keeper is not None:
            best_keeper.close()
    summary["train_wall_clock_s"] = wall_clock()
    summary["total_wall_clock_s"] = time.time() - t0
    return state, summary


# ----------------------------------------------------------------------------- PPO on the loop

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


def ppo_nonfinite(metrics: dict) -> list[str]:
    """PPO's finite check: its own flag over the parameters, and its `ppo/` metrics. (Episode
    means under `train/` are NaN by design in a chunk where no episode ended.)"""
    bad = [k for k in nonfinite_metrics(metrics) if k.startswith("ppo/")]
    return bad or ([] if bool(np.all(metrics["ppo/finite"])) else ["params"])


def ppo_trainable(ppo: ppo_lib.PPO, programs: Programs, loop: LoopConfig) -> Trainable:
    env_steps_per_update = ppo.steps_per_update * loop.num_seeds
    return Trainable(
        init=lambda: programs.init(seed_keys(loop.seed, loop.num_seeds)),
        chunk=programs.chunk,
        steps=lambda state: updates_done(state) * env_steps_per_update,
        total_steps=ppo.num_updates * env_steps_per_update,
        chunk_steps=ppo.updates_per_chunk * env_steps_per_update,
        step_unit="env_steps",
        checkpoint_tree=lambda state: parallel.to_host(learner_state(state)),
        restore=lambda state, tree: state.replace(**parallel.place(tree, learner_state(programs.sharding))),
        nonfinite=ppo_nonfinite,
        counters=lambda state: {"update": updates_done(state)},
        advice="Lower ppo.learning_rate or check the reward scale.",
    )


def plan_text(ppo: ppo_lib.PPO, num_seeds: int, requested_env_steps: int) -> str:
    """'ppo: 585 updates x 2,048 env steps (64 envs x 32) = 1,198,080 env steps (1,200,000 requested ...)'."""
    total = ppo.num_updates * ppo.steps_per_update
    text = (f"ppo: {ppo.num_updates:,} updates x {ppo.steps_per_update:,} env steps ({ppo.num_envs} envs x "
            f"{ppo.steps_per_update // ppo.num_envs} steps) = {total:,} env steps" + (f" per seed, {num_seeds} seeds" if num_seeds > 1 else ""))
    if total != requested_env_steps:
        text += f"; ppo.total_env_steps={requested_env_steps:,} rounds to whole updates"
    return text + f"; {ppo.updates_per_chunk} update(s) per jitted chunk"


def train_ppo(
    ppo: ppo_lib.PPO,
    loop: LoopConfig,
    run: RunDir,
    evaluate: Callable[[Any, int], dict] | None = None,
    resume: bool = False,
    meta: dict | None = None,
    requested_env_steps: int | None = None,
) -> tuple[ppo_lib.TrainState, dict]:
    """Train `loop.num_seeds` seeds of `ppo` in one program on the host loop; returns the final
    state and summary. Checkpoints are numbered in env steps (all seeds together).

    With `requested_env_steps` (the config's `ppo.total_env_steps`) it first prints the plan:
    updates x env steps per update, and what the request rounded down to."""
    if requested_env_steps is not None and parallel.is_primary():
        print(plan_text(ppo, loop.num_seeds, requested_env_steps), flush=True)
    programs = build_programs(ppo, loop.num_seeds, loop.devices)
    if programs.mesh.devices.size > 1:
        print(f"devices: {parallel.describe(programs.mesh)}")
    with jax.set_mesh(programs.mesh):
        return run_loop(ppo_trainable(ppo, programs, loop), loop, run, evaluate, resume, meta)

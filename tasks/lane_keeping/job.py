"""The lane-keeping job: config, `train` (PPO, seeds vmapped) and `evaluate` for the CLI."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab import config as config_lib
from mjxlab import parallel
from mjxlab.envs import wrap_for_training
from mjxlab.nets.actor_critic import ActorCritic, NetworkConfig
from mjxlab.rl import ppo as ppo_lib
from mjxlab.run import loop as loop_lib
from mjxlab.run import plots
from mjxlab.run.checkpoint import Checkpointer
from mjxlab.run.rundir import RunDir

from . import evaluate as eval_lib
from .env import LaneEnvConfig, LaneKeepingEnv


@dataclass(frozen=True)
class ExportConfig:
    on_finish: bool = True  # export ONNX (+ parity report) at the end of training
    opset: int = 17
    parity_observations: int = 1000


@dataclass(frozen=True)
class Config:
    task: str = "lane_keeping"
    env: LaneEnvConfig = field(default_factory=LaneEnvConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    ppo: ppo_lib.PPOConfig = field(default_factory=ppo_lib.PPOConfig)
    loop: loop_lib.LoopConfig = field(default_factory=loop_lib.LoopConfig)
    eval: eval_lib.EvalConfig = field(default_factory=eval_lib.EvalConfig)
    export: ExportConfig = field(default_factory=ExportConfig)


def build_network(cfg: Config) -> ActorCritic:
    return ActorCritic.from_config(cfg.network, cfg.ppo.std_init)


def build_ppo(cfg: Config) -> tuple[LaneKeepingEnv, ppo_lib.PPO]:
    env = LaneKeepingEnv(cfg.env)
    return env, ppo_lib.make_train(cfg.ppo, wrap_for_training(env), build_network(cfg))


def policy_params(state: ppo_lib.TrainState) -> tuple:
    return (state.params, state.obs_stats)


def make_evaluator(cfg: Config, repeats: int, track: str | None = None):
    """A jitted evaluation over spawns x repeats, vmapped over trained seeds."""
    env = LaneKeepingEnv(eval_lib.eval_env_config(cfg.env, cfg.eval, track), max_steps=cfg.eval.max_steps)
    policy = eval_lib.make_policy(build_network(cfg), cfg.ppo.normalize_observations)
    rollout = eval_lib.make_rollout(env, policy, repeats, cfg.eval.max_steps, cfg.eval.trajectory_stride, cfg.ppo.limit_end_deg)
    return env, policy, jax.jit(jax.vmap(rollout))


def train(cfg: Config, run: RunDir, resume: bool = False) -> dict:
    env, ppo = build_ppo(cfg)
    eval_env, _, periodic = make_evaluator(cfg, cfg.eval.periodic_seeds)
    seeds = cfg.loop.num_seeds

    def periodic_eval(state, chunk_index):
        params = parallel.host_readable(policy_params(state))
        episodes = jax.device_get(periodic(params, jax.random.split(jax.random.PRNGKey(chunk_index), seeds)))
        per_seed = [eval_lib.summarize({k: v[i] for k, v in episodes.items()}, eval_env) for i in range(seeds)]
        progress = [s["progress_median"] for s in per_seed]
        laps = [s["lap_completion_rate"] for s in per_seed]
        return {
            "eval/progress_median": float(np.median(progress)),
            "eval/lap_completion_rate": float(np.mean(laps)),
            # per seed, for `mjxlab sweep --summarise` (medians and IQR across seeds)
            "eval/progress_median_per_seed": [float(x) for x in progress],
            "eval/lap_completion_rate_per_seed": [float(x) for x in laps],
        }

    meta = {"config_hash": config_lib.config_hash(cfg)}
    state, summary = loop_lib.train_ppo(ppo, cfg.loop, run, periodic_eval, resume=resume, meta=meta)
    state = state.replace(params=parallel.host_readable(state.params), obs_stats=parallel.host_readable(state.obs_stats))
    if not parallel.is_primary():
        return summary  # several hosts: the first writes the plots, the evaluation and the export
    plots.learning_curves(run)
    summary["final_eval"] = evaluate(run, state=state, cfg=cfg)
    if cfg.export.on_finish:
        from mjxlab.export import lane as lane_export

        summary["export"] = lane_export.export_run(run, out=run.export / "policy.onnx", opset=cfg.export.opset,
                                                   parity_observations=cfg.export.parity_observations)
    (run.path / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def restore_policy(run: RunDir, cfg: Config, seed_index: int = 0, checkpoint: int | None = None) -> tuple:
    """(params, obs_stats) of one trained seed from the run's latest (or a given) checkpoint."""
    _, ppo = build_ppo(cfg)
    shapes = jax.eval_shape(jax.vmap(ppo.init), loop_lib.seed_keys(cfg.loop.seed, cfg.loop.num_seeds))
    ckpt = Checkpointer(run.checkpoints)
    try:
        restored, _ = ckpt.restore(loop_lib.learner_state(shapes), step=checkpoint)
    finally:
        ckpt.close()
    return jax.tree.map(lambda a: jnp.asarray(a)[seed_index], (restored["params"], restored["obs_stats"]))


def evaluate(run: RunDir, state: ppo_lib.TrainState | None = None, cfg: Config | None = None, track: str | None = None,
             seeds: int | None = None, video: bool = True) -> dict:
    """Full evaluation of every trained seed; writes eval/*.json and plots; returns the summary."""
    cfg = cfg or run.load_config()
    if seeds is not None:
        cfg = replace(cfg, eval=replace(cfg.eval, seeds=seeds))
    env, policy, rollout = make_evaluator(cfg, cfg.eval.seeds, track)
    if state is not None:
        params = policy_params(state)
    else:
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *[restore_policy(run, cfg, i) for i in range(cfg.loop.num_seeds)])
    num_seeds = jax.tree.leaves(params)[0].shape[0]
    episodes = jax.device_get(rollout(params, jax.random.split(jax.random.PRNGKey(12345), num_seeds)))
    tag = "eval" if track is None else f"eval_{Path(track).stem}"
    per_seed = []
    for i in range(num_seeds):
        one = {k: v[i] for k, v in episodes.items()}
        summary = eval_lib.summarize(one, env)
        per_seed.append(summary)
        eval_lib.write_report(summary, one, env, run.eval, tag=f"{tag}_seed{i}" if num_seeds > 1 else tag)
    pooled = {k: np.concatenate([v[i] for i in range(num_seeds)]) for k, v in episodes.items()}
    overall = eval_lib.summarize(pooled, env)
    overall["per_seed_progress_median"] = [s["progress_median"] for s in per_seed]
    overall["per_seed_lap_completion_rate"] = [s["lap_completion_rate"] for s in per_seed]
    overall["track"] = str(env.world.track.source)
    (run.eval / f"{tag}_summary.json").write_text(json.dumps(overall, indent=1))
    if video:
        one_params = jax.tree.map(lambda a: a[0], params)
        eval_lib.write_video(env, policy, one_params, cfg.eval.video_steps, run.eval / f"{tag}_rollout.gif")
    return {k: v for k, v in overall.items() if not k.endswith("failure_histogram")}

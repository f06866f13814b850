"""`task: ppo`: mjxlab's PPO on an env you bring (MuJoCo Playground, brax, or an import path).

    mjxlab train configs/playground_cartpole_balance.yaml
    mjxlab train configs/ppo_point_mass.yaml                 # an env of your own (docs/own_env.md)
    mjxlab eval RUN [--episodes N] [--checkpoint last|best|STEP]

The env is built once per run (`mjxlab.envs.sources`); training runs on the host loop with the
seeds vmapped; evaluation is the deterministic policy's episode return (brax's evaluator's count),
median over seeds. The default network is brax's PPO network (policy 4x32, value 5x256, swish,
state-dependent std), so Playground's published `brax_ppo_config` values carry over.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab import config as config_lib
from mjxlab import parallel
from mjxlab.config import ConfigError
from mjxlab.envs import sources
from mjxlab.jobs import option
from mjxlab.nets.actor_critic import ActorCritic, NetworkConfig
from mjxlab.rl import evaluate as eval_lib
from mjxlab.rl import ppo as ppo_lib
from mjxlab.run import loop as loop_lib
from mjxlab.run import plots
from mjxlab.run.checkpoint import Checkpointer
from mjxlab.run.rundir import RunDir

BRAX_NETWORK = NetworkConfig(kind="mlp", hidden=(32, 32, 32, 32), activation="swish", shared_trunk=False,
                             value_hidden=(256, 256, 256, 256, 256), log_std="state")
# brax's PPO defaults where they differ from the seed's: no std schedule, no KL stop, no value or
# gradient clipping, clip 0.3, the entropy of the executed (squashed) action, and a learned scale that
# starts where brax's does (softplus(0) + 0.001)
BRAX_PPO = ppo_lib.PPOConfig(anneal_std=False, kl_target=0.0, value_clip=0.0, max_grad_norm=0.0, clip_eps=0.3,
                             entropy_estimate="squashed", std_init=0.694,
                             num_envs=256, unroll_length=30, num_minibatches=8, num_epochs=4, total_env_steps=1_000_000,
                             gamma=0.995, learning_rate=1e-3, entropy_coef=0.01, normalize_observations=True, reward_scale=10.0,
                             updates_per_chunk=4)


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 16  # per seed, in parallel (brax: num_eval_envs)
    periodic_episodes: int = 8  # per seed, for the evaluations during training
    max_steps: int = 0  # 0: env.episode_length // env.action_repeat


@dataclass(frozen=True)
class Config:
    task: str = "ppo"
    env: sources.EnvSourceConfig = field(default_factory=sources.EnvSourceConfig)
    network: NetworkConfig = BRAX_NETWORK
    ppo: ppo_lib.PPOConfig = BRAX_PPO
    loop: loop_lib.LoopConfig = field(default_factory=lambda: loop_lib.LoopConfig(best_metric="eval/episode_reward"))
    eval: EvalConfig = field(default_factory=EvalConfig)


@dataclass(frozen=True)
class EvalRequest:
    """`mjxlab eval RUN` of a ppo run: the deterministic policy's episode return, every seed."""

    episodes: int = option(0, "episodes per seed (0: the run's eval.episodes)")
    checkpoint: str = option("last", "last, best or a step number")


def tiny_overrides() -> list[str]:
    """The smallest run of this job (tests/test_jobs.py): the shipped point-mass env."""
    return ["env.make=mjxlab.tasks.ppo.examples:make_point_mass", "env.episode_length=20", "ppo.num_envs=8",
            "ppo.unroll_length=5", "ppo.num_minibatches=2", "ppo.num_epochs=1", "ppo.total_env_steps=160",
            "ppo.updates_per_chunk=2", "network.hidden=[8]", "network.value_hidden=[8]", "eval.episodes=2",
            "eval.periodic_episodes=2", "loop.eval_every_chunks=1", "loop.checkpoint_every_chunks=1"]


class Built:
    """What one run needs, built once: the training env, the network, PPO and the evaluator."""

    def __init__(self, cfg: Config):
        base = sources.make_base_env(cfg.env)
        self.env = sources.wrap_for_training(base, cfg.env)
        obs_size = base.observation_size
        if isinstance(obs_size, dict):
            raise ConfigError(f"{sources.source_name(cfg.env)} observes a dict {obs_size}: this job takes one observation "
                              "array (for Playground envs with a 'state' key, pick a variant that returns an array)")
        if cfg.network.kind == "pixel" and len(np.shape(np.zeros(obs_size))) != 3:
            raise ConfigError(f"network.kind=pixel needs NCHW image observations; {sources.source_name(cfg.env)} observes {obs_size}")
        self.network = ActorCritic.from_config(cfg.network, action_size=sources.action_size(base), std_init=cfg.ppo.std_init)
        self.ppo = ppo_lib.make_train(cfg.ppo, self.env, self.network)
        self.max_steps = cfg.eval.max_steps or cfg.env.episode_length // cfg.env.action_repeat
        self._rollouts: dict[int, Any] = {}

    def rollout(self, episodes: int):
        """jit(vmap over seeds) of `rollout(policy_params [seeds], rngs [seeds]) -> returns`, one
        program per episode count (periodic and final evaluations share it when they agree)."""
        if episodes not in self._rollouts:
            one = eval_lib.make_episode_rollout(self.env, self.ppo.policy.deterministic, episodes, self.max_steps)
            self._rollouts[episodes] = jax.jit(jax.vmap(one))
        return self._rollouts[episodes]


def summarize(returns: np.ndarray) -> dict:
    """[seeds, episodes] returns -> median over seeds of each seed's mean return, and per seed."""
    per_seed = [float(np.mean(r)) for r in returns]
    return {"eval/episode_reward": float(np.median(per_seed)), "eval/episode_reward_per_seed": per_seed}


def policy_params(state: ppo_lib.TrainState) -> tuple:
    return (state.params, state.obs_stats)


def train(cfg: Config, run: RunDir, resume: bool = False) -> dict:
    built = Built(cfg)
    periodic = built.rollout(cfg.eval.periodic_episodes)
    seeds = cfg.loop.num_seeds
    print(f"env: {sources.source_name(cfg.env)}, action size {built.network.action_size}, "
          f"{built.ppo.num_updates} updates of {built.ppo.steps_per_update:,} env steps")

    def periodic_eval(state, chunk_index):
        params = parallel.host_readable(policy_params(state))
        out = periodic(params, jax.random.split(jax.random.PRNGKey(1000 + chunk_index), seeds))
        return summarize(np.asarray(jax.device_get(out["episode_return"])))

    meta = {"config_hash": config_lib.config_hash(cfg)}
    state, summary = loop_lib.train_ppo(built.ppo, cfg.loop, run, periodic_eval, resume=resume, meta=meta)
    if not parallel.is_primary():
        return summary
    plots.learning_curves(run)
    state = state.replace(params=parallel.host_readable(state.params), obs_stats=parallel.host_readable(state.obs_stats))
    summary["final_eval"] = evaluate(run, EvalRequest(), state=state, cfg=cfg, built=built)
    return summary


def restore_policies(run: RunDir, cfg: Config, built: Built, checkpoint: str = "last") -> tuple:
    """(params, obs_stats) of every trained seed, stacked [seeds, ...], in one restore."""
    shapes = jax.eval_shape(jax.vmap(built.ppo.init), loop_lib.seed_keys(cfg.loop.seed, cfg.loop.num_seeds))
    ckpt = Checkpointer(run.checkpoints)
    try:
        restored, _ = ckpt.restore(loop_lib.learner_state(shapes), step=checkpoint)
    finally:
        ckpt.close()
    return jax.tree.map(jnp.asarray, (restored["params"], restored["obs_stats"]))


def evaluate(run: RunDir, request: EvalRequest = EvalRequest(), state: ppo_lib.TrainState | None = None,
             cfg: Config | None = None, built: Built | None = None) -> dict:
    """Episode return of every trained seed (of `state`, else of the request's checkpoint)."""
    cfg = cfg or run.load_config()
    if request.episodes:
        cfg = replace(cfg, eval=replace(cfg.eval, episodes=request.episodes))
    built = built or Built(cfg)
    params = policy_params(state) if state is not None else restore_policies(run, cfg, built, request.checkpoint)
    num_seeds = jax.tree.leaves(params)[0].shape[0]
    out = jax.device_get(built.rollout(cfg.eval.episodes)(params, jax.random.split(jax.random.PRNGKey(12345), num_seeds)))
    returns = np.asarray(out["episode_return"])
    summary = {**summarize(returns), "episode_length_mean": float(np.mean(out["episode_length"])),
               "episodes_per_seed": cfg.eval.episodes, "env": sources.source_name(cfg.env),
               "checkpoint": "in memory" if state is not None else request.checkpoint}
    tag = "eval" if state is not None else f"eval-{request.checkpoint}"
    run.eval.mkdir(parents=True, exist_ok=True)
    (run.eval / f"{tag}.json").write_text(json.dumps({**summary, "episode_return": returns.tolist()}, indent=1))
    print(f"evaluation ({summary['checkpoint']}): episode reward {summary['eval/episode_reward']:.2f} "
          f"(median over {num_seeds} seed(s)); written: {run.eval / f'{tag}.json'}")
    return summary

"""Training wrappers: resampling auto-reset, episode statistics, vmapping (brax's), the standard stack.

`TRAIN_PROGRESS` is the one channel from trainer to env: an env that puts this key into its
state's `info` at reset gets training progress in [0, 1] written there by the trainer before every
step (a curriculum: the lane env ramps its steering limit from it). `AutoReset` carries it across
resets; nothing else task-specific passes through the wrappers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import VmapWrapper

from .base import PixelEnv

TRAIN_PROGRESS = "train_progress"
_RESET_KEY = "autoreset_rng"  # AutoReset's own key, for envs that keep none in info["rng"]


class AutoReset(Wrapper):
    """On `done`, replace the state by a freshly drawn initial one (for one, unbatched env; a
    `PixelEnv` chooses it with `initial_after`, seeing the finished episode).

    The returned state keeps the finished episode's `reward`, `done`, `metrics` and
    `info["truncation"]` (a time limit, brax's flag), so a learner sees how the episode ended;
    everything else (physics, bookkeeping, obs) is the new episode's.
    The reset key is the env's own `state.info["rng"]` when it keeps one, else a key of the
    wrapper's. Keys named in `carry_info` (the trainer's `TRAIN_PROGRESS`) survive the reset.
    """

    def __init__(self, env: Env, carry_info: tuple[str, ...] = (TRAIN_PROGRESS,)):
        super().__init__(env)
        self.carry_info = carry_info

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        if "rng" in state.info:
            return state
        return state.replace(info={**state.info, _RESET_KEY: jax.random.fold_in(rng, 1)})

    def step(self, state: State, action: jax.Array) -> State:
        base = self.env.unwrapped
        pixel = isinstance(base, PixelEnv) and self.env is base
        key_name = "rng" if "rng" in state.info else _RESET_KEY
        state = state.replace(done=jnp.zeros_like(state.done))  # an env that never sets `done` must not inherit the last one
        stepped = base.advance(state, action) if pixel else self.env.step(state, action)
        rng, reset_rng = jax.random.split(stepped.info[key_name])
        fresh = base.initial_after(reset_rng, stepped) if pixel else self.env.reset(reset_rng)
        own_key = {_RESET_KEY: rng} if key_name == _RESET_KEY else {}  # an env's own "rng" is its fresh state's
        fresh = fresh.replace(info={**fresh.info, **own_key, **{k: stepped.info[k] for k in self.carry_info if k in stepped.info}})
        done = stepped.done.astype(bool)
        pick = lambda new, old: jnp.where(done, new, old)  # noqa: E731
        pipeline_state = jax.tree.map(pick, fresh.pipeline_state, stepped.pipeline_state)
        info = jax.tree.map(pick, fresh.info, {**stepped.info, key_name: rng})
        if "truncation" in stepped.info:  # how the finished episode ended, not the fresh one's 0
            info["truncation"] = stepped.info["truncation"]
        state = stepped.replace(pipeline_state=pipeline_state, info=info)
        obs = base.observe(state) if pixel else jax.tree.map(pick, fresh.obs, stepped.obs)
        return state.replace(obs=obs)


class EpisodeStats(Wrapper):
    """Adds `metrics["episode_return"]` and `metrics["episode_length"]`: the running sums of the
    current episode, which a learner reads where `done` (works batched or not, outside any
    auto-reset: the sums restart on the step after a `done`). The inner env never sees these keys
    (brax's EpisodeWrapper tracks every metric it was reset with)."""

    KEYS = ("episode_return", "episode_length")

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zero = jnp.zeros_like(state.reward)
        return state.replace(metrics={**state.metrics, **{k: zero for k in self.KEYS}})

    def step(self, state: State, action: jax.Array) -> State:
        restart = state.done.astype(bool)
        ret = jnp.where(restart, 0.0, state.metrics["episode_return"])
        length = jnp.where(restart, 0.0, state.metrics["episode_length"])
        inner = state.replace(metrics={k: v for k, v in state.metrics.items() if k not in self.KEYS})
        stepped = self.env.step(inner, action)
        return stepped.replace(metrics={**stepped.metrics, "episode_return": ret + stepped.reward, "episode_length": length + 1.0})


def wrap_for_training(env: Env) -> Env:
    """Auto-reset per env, then vmap: `reset(rngs[N])`, `step(states, actions[N, A])`."""
    return VmapWrapper(AutoReset(env))

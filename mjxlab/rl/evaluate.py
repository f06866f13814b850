"""Episode return of a deterministic policy on a batched training env, as brax's evaluator counts it.

Each of `num_envs` envs runs one episode from a fresh reset for at most `max_steps` steps; the
reward is summed up to and including the step where the episode first ends (auto-reset after it
is ignored). Vmapped over trained seeds by the caller.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

PolicyFn = Callable[[Any, jax.Array], jax.Array]  # (policy params, obs [B, ...]) -> action [B, A]


def make_episode_rollout(env: Any, policy: PolicyFn, num_envs: int, max_steps: int) -> Callable[[Any, jax.Array], dict]:
    """A jittable `rollout(policy_params, rng) -> {"episode_return": [num_envs], "episode_length": [num_envs]}`."""

    def rollout(policy_params: Any, rng: jax.Array) -> dict:
        state = env.reset(jax.random.split(rng, num_envs))

        def step(carry, _):
            state, ret, length, active = carry
            state = env.step(state, policy(policy_params, state.obs))
            ret = ret + jnp.where(active, state.reward, 0.0)
            length = length + active.astype(jnp.float32)
            active = active & ~state.done.astype(bool)
            return (state, ret, length, active), None

        zeros = jnp.zeros(num_envs)
        (_, ret, length, _), _ = jax.lax.scan(step, (state, zeros, zeros, jnp.ones(num_envs, bool)), None, max_steps)
        return {"episode_return": ret, "episode_length": length}

    return rollout

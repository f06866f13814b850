"""An env a user brings, importable as `own_env:make` (the tests put this folder on the path):
a 3-D action that must match the sign pattern of a random observation."""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class SignMatch(Env):
    def reset(self, rng):
        obs = jax.random.normal(rng, (4,))
        return State(pipeline_state=None, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()), metrics={}, info={"rng": rng})

    def step(self, state, action):
        target = jnp.sign(state.obs[:3])
        rng, key = jax.random.split(state.info["rng"])
        reward = -jnp.mean(jnp.abs(action - 0.9 * target))
        return state.replace(obs=jax.random.normal(key, (4,)), reward=reward, info={**state.info, "rng": rng})

    @property
    def observation_size(self):
        return 4

    @property
    def action_size(self):
        return 3

    @property
    def backend(self):
        return "jax"


def make(**kwargs):
    return SignMatch()

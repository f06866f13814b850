"""A minimal brax `Env` of your own, trained by `configs/ppo_point_mass.yaml` (docs/own_env.md).

A point mass on a plane must reach a target: observation (position, velocity, target), action a
2-D force in [-1, 1]^2, reward minus the distance, an episode of 100 steps (set by the job's
`env.episode_length`). Pure JAX, no physics engine: it trains in a minute on a laptop CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class PointMass(Env):
    def __init__(self, dt: float = 0.05, force: float = 2.0):
        self.dt, self.force = dt, force

    def reset(self, rng: jax.Array) -> State:
        pos_rng, target_rng = jax.random.split(rng)
        pos = jax.random.uniform(pos_rng, (2,), minval=-1.0, maxval=1.0)
        target = jax.random.uniform(target_rng, (2,), minval=-1.0, maxval=1.0)
        x = {"pos": pos, "vel": jnp.zeros(2), "target": target}
        return State(pipeline_state=x, obs=self._obs(x), reward=jnp.zeros(()), done=jnp.zeros(()), metrics={}, info={"rng": rng})

    def step(self, state: State, action: jax.Array) -> State:
        x = state.pipeline_state
        vel = 0.9 * x["vel"] + self.dt * self.force * action
        x = {**x, "pos": jnp.clip(x["pos"] + self.dt * vel, -2.0, 2.0), "vel": vel}
        reward = -jnp.linalg.norm(x["pos"] - x["target"])
        return state.replace(pipeline_state=x, obs=self._obs(x), reward=reward)

    def _obs(self, x: dict) -> jax.Array:
        return jnp.concatenate([x["pos"], x["vel"], x["target"]])

    @property
    def observation_size(self) -> int:
        return 6

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jax"


def make_point_mass(**kwargs) -> PointMass:
    """The `env.make` entry point: `env.make=mjxlab.tasks.ppo.examples:make_point_mass`."""
    return PointMass(**kwargs)

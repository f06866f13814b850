"""`PixelEnv`: a brax Env whose observation is rendered from its state."""

from __future__ import annotations

import abc

import jax
from brax.envs.base import Env, State


class PixelEnv(Env, abc.ABC):
    """reset = observe(initial(rng)); step = observe(advance(state, action))."""

    @abc.abstractmethod
    def initial(self, rng: jax.Array) -> State:
        """A fresh episode's state; its obs is a placeholder until `observe`."""

    @abc.abstractmethod
    def advance(self, state: State, action: jax.Array) -> State:
        """Physics, reward and done for one control step; obs left stale."""

    @abc.abstractmethod
    def observe(self, state: State) -> jax.Array:
        """Render the observation of a state."""

    def initial_after(self, rng: jax.Array, finished: State) -> State:
        """The next episode's state once `finished` is done (what `AutoReset` starts). By default a
        fresh `initial`; an env may start from where the last episode failed (the lane env's rewind)."""
        return self.initial(rng)

    def reset(self, rng: jax.Array) -> State:
        state = self.initial(rng)
        return state.replace(obs=self.observe(state))

    def step(self, state: State, action: jax.Array) -> State:
        state = self.advance(state, action)
        return state.replace(obs=self.observe(state))

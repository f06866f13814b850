"""The env API is brax's (`brax.envs.base.Env`, `State`), plus what pixel envs need to run wide.

`PixelEnv` splits a step into `advance` (physics, reward, done) and `observe` (render), so that
`AutoReset` can respawn finished envs *before* rendering: one render per step instead of two.
Unlike brax's `AutoResetWrapper`, which replays each env's first state, `AutoReset` draws a fresh
initial state (new spawn, new domain-randomisation sample) every episode.
"""

from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from .base import PixelEnv
from .wrappers import TRAIN_PROGRESS, AutoReset, EpisodeStats, wrap_for_training

__all__ = ["Env", "State", "Wrapper", "PixelEnv", "AutoReset", "EpisodeStats", "EpisodeWrapper", "VmapWrapper",
           "TRAIN_PROGRESS", "wrap_for_training"]

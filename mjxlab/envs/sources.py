"""Bring your own env: build a batched, auto-resetting training env from a config section.

    env: {playground: CartpoleBalance, impl: jax, config_overrides: {...}}    # MuJoCo Playground
    env: {brax: inverted_pendulum, kwargs: {backend: mjx}}                   # brax.envs
    env: {make: "my_package.my_module:make_env", kwargs: {...}}             # any brax `Env`

Exactly one source is named. Playground and brax envs get the wrappers their own trainers use
(`wrap_for_brax_training`, `brax.envs.wrappers.training.wrap`: episode limit with
`info["truncation"]`, action repeat, vmap, auto-reset to the episode's first state), so brax's PPO
and ours can train the very same env object. An import-path env gets the episode limit and
mjxlab's resampling `AutoReset` (a fresh initial state each episode). All of them report
`episode_return` and `episode_length` in their metrics (`EpisodeStats`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
from mjxlab_deploy import import_path

from mjxlab.config import ConfigError

from .wrappers import AutoReset, EpisodeStats

SOURCES = ("playground", "brax", "make")
EXTRA_HINT = "pip install 'mjxlab[playground]'"


@dataclass(frozen=True)
class EnvSourceConfig:
    playground: str = ""  # a MuJoCo Playground env name, e.g. CartpoleBalance (pip install 'mjxlab[playground]')
    brax: str = ""  # a brax env name, e.g. inverted_pendulum (brax.envs.get_environment)
    make: str = ""  # "package.module:function" returning a brax Env; called with `kwargs`
    kwargs: dict[str, Any] = field(default_factory=dict)  # brax / make: constructor arguments
    config_overrides: dict[str, Any] = field(default_factory=dict)  # playground: overrides of its env config
    impl: str = "auto"  # playground physics: jax | warp | auto (jax on CPU or without warp-lang, else Playground's default)
    episode_length: int = 1000
    action_repeat: int = 1


def source_name(cfg: EnvSourceConfig) -> str:
    """'playground:CartpoleBalance', 'brax:ant' or 'make:pkg.mod:fn' (for logs and records)."""
    kind = _source_kind(cfg)
    return f"{kind}:{getattr(cfg, kind)}"


def _source_kind(cfg: EnvSourceConfig) -> str:
    named = [k for k in SOURCES if getattr(cfg, k)]
    if len(named) != 1:
        got = ", ".join(f"env.{k}={getattr(cfg, k)!r}" for k in named) or "none"
        raise ConfigError(f"name exactly one env source: env.playground, env.brax or env.make (got {got}); "
                          "e.g. env.playground=CartpoleBalance, env.brax=inverted_pendulum, env.make=my_pkg.envs:make_env")
    return named[0]


def load_callable(path: str) -> Callable[..., Any]:
    """`package.module:function` -> the function, with errors that say which part is wrong."""
    try:
        return import_path.load_callable(path, "env.make", "my_pkg.envs:make_env")
    except ValueError as err:
        raise ConfigError(str(err)) from None


def _warp_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("warp") is not None


def make_base_env(cfg: EnvSourceConfig) -> Any:
    """The unwrapped env the config names."""
    kind = _source_kind(cfg)
    if kind == "playground":
        try:
            from mujoco_playground import registry
        except ImportError:
            raise ConfigError(f"env.playground={cfg.playground!r} needs MuJoCo Playground: {EXTRA_HINT}") from None
        if cfg.playground not in registry.ALL_ENVS:
            raise ConfigError(f"env.playground={cfg.playground!r} is not a Playground env; e.g. "
                              f"{', '.join(sorted(registry.ALL_ENVS)[:8])}, ... (mujoco_playground.registry.ALL_ENVS)")
        overrides = dict(cfg.config_overrides)
        impl = cfg.impl if cfg.impl != "auto" else ("jax" if jax.default_backend() == "cpu" or not _warp_installed() else "")
        if impl:
            overrides["impl"] = impl
        return registry.load(cfg.playground, config_overrides=overrides)
    if kind == "brax":
        import brax.envs

        if cfg.brax not in brax.envs._envs:  # noqa: SLF001 - brax keeps its registry private
            raise ConfigError(f"env.brax={cfg.brax!r} is not a brax env; available: {', '.join(sorted(brax.envs._envs))}")
        try:
            return brax.envs.get_environment(cfg.brax, **cfg.kwargs)
        except AttributeError as err:
            if "geom_solmix" not in str(err):
                raise
            import mujoco

            raise ConfigError(f"env.brax={cfg.brax!r}: brax {brax.__version__}'s bundled MJCF envs do not load with mujoco "
                              f"{mujoco.__version__} (brax reads MjModel.geom_solmix, which mujoco 4 removed). Use the "
                              "Playground twin (env.playground=..., e.g. CartpoleBalance), an env of your own "
                              "(env.make=pkg.mod:fn), or a brax-registered env that builds no MJCF model") from None
    env = load_callable(cfg.make)(**cfg.kwargs)
    for needed in ("reset", "step", "observation_size", "action_size"):
        if not hasattr(env, needed):
            raise ConfigError(f"env.make={cfg.make!r} returned {type(env).__name__}, which has no {needed!r}: return a brax Env")
    return env


def wrap_for_training(env: Any, cfg: EnvSourceConfig) -> Any:
    """Batched (`reset(rngs[N])`, `step(states, actions[N, A])`), auto-resetting, episode-limited."""
    from brax.envs.wrappers import training

    kind = _source_kind(cfg)
    if kind == "playground":
        from mujoco_playground import wrapper

        wrapped = wrapper.wrap_for_brax_training(env, episode_length=cfg.episode_length, action_repeat=cfg.action_repeat)
    elif kind == "brax":
        wrapped = training.wrap(env, episode_length=cfg.episode_length, action_repeat=cfg.action_repeat)
    else:
        episodic = training.EpisodeWrapper(env, cfg.episode_length, cfg.action_repeat)
        wrapped = training.VmapWrapper(AutoReset(episodic))
    return EpisodeStats(wrapped)


def action_size(env: Any) -> int:
    size = env.action_size
    if not isinstance(size, int):
        raise ConfigError(f"{type(env).__name__}.action_size = {size!r}: PPO here takes one flat continuous action vector")
    return size

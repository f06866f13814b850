"""The peer: the same lane env and network trained by `brax.training.agents.ppo`.

brax's PPO keeps separate policy and value networks and a state-independent tanh-Normal; here
both are the seed's pixel trunk (`PixelTrunk`) with the same sizes, so the comparison is
trainer against trainer. brax has no steering-limit schedule: it trains at the full 90 deg/s.

brax 0.14.2 calls `jax.device_put_replicated`, which jax 0.10 removed; `_shim_device_put_replicated`
maps it onto a stacked `jax.device_put` (the one-host case brax needs here).
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp

from mjxlab.nets.actor_critic import NetworkConfig, PixelTrunk
from mjxlab.rl import ppo


def _shim_device_put_replicated() -> None:
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x, devices):
        if len(devices) != 1:
            raise NotImplementedError("the shim covers brax's one-device path only")
        return jax.device_put(jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)]), x), devices[0])

    jax.device_put_replicated = device_put_replicated


def make_network_factory(net_cfg: NetworkConfig):
    """A brax `network_factory` whose policy and value nets are the seed's pixel network."""
    import flax.linen as nn
    from brax.training import distribution, networks
    from brax.training.agents.ppo.networks import PPONetworks

    class Net(nn.Module):
        outputs: int

        @nn.compact
        def __call__(self, obs):
            lead = obs.shape[:-3]  # brax applies it to [T, B, C, H, W] as well as [B, C, H, W]
            out = nn.Dense(self.outputs)(PixelTrunk.from_config(net_cfg)(obs.reshape((-1,) + obs.shape[-3:])))
            return out.reshape(lead + (self.outputs,))

    def factory(observation_size, action_size, preprocess_observations_fn=lambda x, y: x, **_):
        dist = distribution.NormalTanhDistribution(event_size=action_size)
        policy, value = Net(dist.param_size), Net(1)
        dummy = jnp.zeros((1,) + tuple(observation_size))
        return PPONetworks(
            policy_network=networks.FeedForwardNetwork(
                init=lambda key: policy.init(key, dummy), apply=lambda proc, params, obs: policy.apply(params, preprocess_observations_fn(obs, proc))
            ),
            value_network=networks.FeedForwardNetwork(
                init=lambda key: value.init(key, dummy), apply=lambda proc, params, obs: value.apply(params, preprocess_observations_fn(obs, proc))[..., 0]
            ),
            parametric_action_distribution=dist,
        )

    return factory, Net


def train_brax(cfg, num_timesteps: int, num_evals: int = 3) -> dict[str, Any]:
    """Train with brax PPO at our batch geometry and constants; returns throughput and params."""
    _shim_device_put_replicated()
    from brax.training.agents.ppo import train as brax_ppo

    from .env import LaneKeepingEnv

    p = cfg.ppo
    factory, net_cls = make_network_factory(cfg.network)
    times: list[tuple[int, float]] = []
    t0 = time.time()
    _, params, _ = brax_ppo.train(
        environment=LaneKeepingEnv(cfg.env), num_timesteps=num_timesteps, episode_length=cfg.env.max_steps,
        num_envs=p.num_envs, unroll_length=p.unroll_length, batch_size=ppo.brax_batch_size(p),
        num_minibatches=p.num_minibatches, num_updates_per_batch=p.num_epochs, learning_rate=p.learning_rate,
        entropy_cost=p.entropy_coef, discounting=p.gamma, gae_lambda=p.gae_lambda, clipping_epsilon=p.clip_eps,
        max_grad_norm=p.max_grad_norm, normalize_advantage=True, network_factory=factory, num_evals=num_evals,
        num_eval_envs=16, seed=cfg.loop.seed, progress_fn=lambda step, m: times.append((int(step), time.time() - t0)),
    )
    wall = time.time() - t0
    # brax's first progress call is its step-0 eval, before the training step compiles: the steady
    # rate starts at the second call (after one compiled training epoch and its eval)
    (s0, t_first), (s1, t_last) = times[1 if len(times) >= 3 else 0], times[-1]
    return {"params": params, "net_cls": net_cls, "wall_clock_s": wall, "env_steps_per_s": times[-1][0] / wall,
            "steady_env_steps_per_s": (s1 - s0) / max(t_last - t_first, 1e-9), "progress_calls": times}

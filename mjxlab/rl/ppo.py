"""Squashed-Gaussian PPO (seed 004), pure-functional, thousands of environments wide.

Actions live in [-1, 1]^A for any A: the policy is a pre-tanh Normal `u ~ N(mu(o), sigma(o))` per
dimension and the env receives `tanh(u)`; what an action means (a steering rate, joint targets) is
the env's business, and so is any curriculum. The log-probability PPO uses is that of the executed
action, with the tanh change of variables, summed over the dimensions:

    log p(a) = sum_d [log N(u_d; mu_d, sigma_d) - log(1 - tanh(u_d)^2)]

(The seed's code adds the last term instead of subtracting it; the term depends only on `u`, so it
cancels in the PPO ratio and in the KL estimate and training is unaffected, but only the form above
is a density: `tests/test_ppo.py` checks it against a numerical reference.)

Training progress reaches the env through one channel: when the env's state carries
`info["train_progress"]` (`mjxlab.envs.TRAIN_PROGRESS`), the trainer writes the fraction of the
step budget done into it before every step (the lane env ramps its steering limit from it).

Layout, top to bottom: distribution, schedules, config, state, advantages, minibatches,
`make_train` (rollout, loss, epoch, update). Everything is a pure function of pytrees; `train(rng)`
is the whole run and `vmap`s over seeds, and `update_chunk` runs K updates for the host loop in
`mjxlab.run.loop`.

Several devices: the functions are the same; the host loop places the state on a device mesh and
the rollout batch and minibatches carry "env"-axis sharding hints (`mjxlab.parallel`), identities
outside a mesh. With `minibatch_split="per_env"` no sample leaves the device that simulated it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjxlab.config import ConfigError
from mjxlab.envs.wrappers import TRAIN_PROGRESS
from mjxlab.parallel import shard_env_axis

LOG_2 = math.log(2.0)
MINIBATCH_SPLITS = ("global", "per_env")

# ----------------------------------------------------------------------------- distribution


def log1m_tanh_sq(u: jax.Array) -> jax.Array:
    """log(1 - tanh(u)^2), computed stably as 2 (log 2 - u - softplus(-2u))."""
    return 2.0 * (LOG_2 - u - jax.nn.softplus(-2.0 * u))


def normal_log_prob(u: jax.Array, mu: jax.Array, log_std: jax.Array) -> jax.Array:
    return -0.5 * jnp.square((u - mu) / jnp.exp(log_std)) - log_std - 0.5 * math.log(2 * math.pi)


def squashed_log_prob(u: jax.Array, mu: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of the executed action `a = tanh(u)` given its pre-tanh `u`, summed over the
    last (action) axis: [..., A] -> [...]."""
    return jnp.sum(normal_log_prob(u, mu, log_std) - log1m_tanh_sq(u), axis=-1)


def action_log_prob(a: jax.Array, mu: jax.Array, log_std: jax.Array, eps: float = 1e-6) -> jax.Array:
    """Log-density of an executed action `a` in (-1, 1)^A, [..., A] -> [...]."""
    u = jnp.arctanh(jnp.clip(a, -1 + eps, 1 - eps))
    return squashed_log_prob(u, mu, log_std)


def normal_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of the base Normal, summed over the action axis (the seed's proxy for the squashed
    policy's entropy): [..., A] -> [...]."""
    return jnp.sum(0.5 + 0.5 * math.log(2 * math.pi) + log_std, axis=-1)


def squashed_entropy(mu: jax.Array, log_std: jax.Array, rng: jax.Array) -> jax.Array:
    """One-sample estimate of the executed action's entropy, H(tanh u) = H(u) + E[log(1 - tanh(u)^2)]
    (brax's), with a reparameterised u: [..., A] -> [...]. Unlike the base Normal's, it falls once
    the spread saturates tanh, so an entropy bonus cannot drive a learned std without bound."""
    u = mu + jnp.exp(log_std) * jax.random.normal(rng, mu.shape)
    return normal_entropy(log_std) + jnp.sum(log1m_tanh_sq(u), axis=-1)


ENTROPY_ESTIMATES = ("normal", "squashed")


# ----------------------------------------------------------------------------- config + schedules


@dataclass(frozen=True)
class PPOConfig:
    """Seed 004's PPO constants by default; the wide-batch knobs are the first block."""

    num_envs: int = 4096
    unroll_length: int = 32  # steps per env per unroll; GAE bootstraps at the end of each unroll
    # unrolls per update, one after another with the same policy: batch = num_envs * unroll_length *
    # unrolls_per_update (brax's batch_size * num_minibatches = num_envs * unrolls_per_update)
    unrolls_per_update: int = 1
    num_minibatches: int = 8
    # "global": each epoch's minibatches are a random permutation of the whole batch (the seed's).
    # "per_env": each minibatch holds every env at a random 1/num_minibatches of its steps, so when
    # the env batch is sharded over devices no sample leaves its device (docs/multi_gpu.md).
    minibatch_split: str = "global"
    total_env_steps: int = 50_000_000
    updates_per_chunk: int = 10  # K updates per jitted call of the host loop

    num_epochs: int = 5
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip: float = 0.25  # <= 0: no value clipping (brax's default)
    kl_target: float = 0.05  # stop the epoch loop once an epoch's mean approx-KL exceeds it; <= 0: never
    entropy_coef: float = 0.01
    # "normal": the base Normal's entropy (the seed's; with the std schedule it is a constant);
    # "squashed": the executed action's, sampled (brax's; `squashed_entropy`), for a learned std
    entropy_estimate: str = "normal"
    learning_rate: float = 3e-4
    anneal_learning_rate: bool = False  # linear decay to 0 over training (the seed keeps it constant)
    max_grad_norm: float = 0.5  # <= 0: no gradient clipping (brax's default)
    normalize_advantages: bool = True
    normalize_observations: bool = False  # running mean/std over all pixels, folded into the exported graph
    normalize_rewards: bool = False  # divide rewards by the running std of the discounted return
    reward_scale: float = 1.0
    # how the rollout keeps observations until the update: "float32", or "uint8_levels" for envs whose
    # observations are 8-bit levels k/255 in [0, 1] (camera images): kept as k, a quarter of the
    # memory, and the network gets the same floats back (`ppo/obs_storage_error` is 0; it says when not)
    rollout_obs: str = "float32"

    # Exploration schedule on training progress p in [0, 1] (fraction of total_env_steps). The seed
    # counts "episodes" with a counter that advances once per PPO update (<= 512 steps): its 800
    # lands at about 16% of its ~5000-update runs, hence the default below.
    std_init: float = 0.35
    std_min: float = 0.10
    std_anneal_end: float = 0.16
    anneal_std: bool = True  # overwrite the log-std parameter with the schedule after every update (the seed does)

    # XLA:CPU runs convolutions inside loops several times slower than outside them: on CPU, unroll
    # the epoch and minibatch loops (same result; epochs after a KL stop are computed and discarded).
    unroll_update: bool = False
    inject_nan_at_update: int = -1  # testing aid: poison the loss at this update (NaN guard test)


def linear_schedule(start: float, end: float, ramp_end: float, progress: jax.Array) -> jax.Array:
    frac = jnp.clip(progress / max(ramp_end, 1e-9), 0.0, 1.0)
    return start + frac * (end - start)


def exploration_std(cfg: PPOConfig, progress: jax.Array) -> jax.Array:
    return jnp.maximum(linear_schedule(cfg.std_init, cfg.std_min, cfg.std_anneal_end, progress), cfg.std_min)


def num_updates(cfg: PPOConfig) -> int:
    return max(1, cfg.total_env_steps // steps_per_update(cfg))


def steps_per_update(cfg: PPOConfig) -> int:
    return cfg.num_envs * cfg.unroll_length * cfg.unrolls_per_update


def brax_batch_size(cfg: PPOConfig) -> int:
    """brax PPO's `batch_size` for the same batch (brax: batch_size * num_minibatches sequences of
    unroll_length steps per update = num_envs * unrolls_per_update)."""
    return cfg.num_envs * cfg.unrolls_per_update // cfg.num_minibatches


# ----------------------------------------------------------------------------- state


class RunningStats(struct.PyTreeNode):
    """Running mean/variance of shape `mean.shape` (Chan et al. parallel update): scalar over all
    pixels of a frame (the seed's), or one per feature of a vector observation."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, shape: tuple[int, ...] = ()) -> "RunningStats":
        return cls(mean=jnp.zeros(shape), var=jnp.ones(shape), count=jnp.full((), 1e-4))

    def update(self, x: jax.Array) -> "RunningStats":
        """Fold in `x` of shape [..., *mean.shape] (every leading axis is a sample axis)."""
        axes = tuple(range(x.ndim - self.mean.ndim))
        batch_mean, batch_var, n = jnp.mean(x, axis=axes), jnp.var(x, axis=axes), x.size // max(self.mean.size, 1)
        delta = batch_mean - self.mean
        total = self.count + n
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + jnp.square(delta) * self.count * n / total
        return RunningStats(mean=mean, var=m2 / total, count=total)

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var + 1e-8)


class TrainState(struct.PyTreeNode):
    params: Any
    opt_state: Any
    obs_stats: RunningStats
    return_stats: RunningStats
    running_return: jax.Array  # [num_envs] discounted return, for reward normalisation
    env_state: Any
    rng: jax.Array
    update: jax.Array  # number of updates done


class Transition(NamedTuple):
    obs: jax.Array
    u: jax.Array  # pre-tanh sample [A]
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array  # the episode was cut by a time limit, not ended by the task (brax's `info["truncation"]`)
    episode: dict  # per-step episode metrics, counted where done
    obs_storage_error: jax.Array  # per env, max |stored - observed| of its observation (0 when kept as float32)


ROLLOUT_OBS = ("float32", "uint8_levels")


def store_obs(obs: jax.Array, how: str) -> jax.Array:
    """Observations as the rollout keeps them (`PPOConfig.rollout_obs`)."""
    return jnp.round(jnp.clip(obs, 0.0, 1.0) * 255.0).astype(jnp.uint8) if how == "uint8_levels" else obs


def load_obs(stored: jax.Array) -> jax.Array:
    """The float32 observations back from `store_obs` (k * (1/255), as an 8-bit camera computes them)."""
    return stored.astype(jnp.float32) * (1.0 / 255.0) if stored.dtype == jnp.uint8 else stored


def storage_error(stored: jax.Array, obs: jax.Array) -> jax.Array:
    """Per env [B]: the largest change `store_obs` made to its observation."""
    return jnp.max(jnp.abs(load_obs(stored) - obs).reshape(obs.shape[0], -1), axis=1)


def normalize_obs(obs: jax.Array, stats: RunningStats, enabled: bool) -> jax.Array:
    return (obs - stats.mean) / stats.std if enabled else obs


def obs_stats_shape(obs: jax.Array) -> tuple[int, ...]:
    """Statistics per feature for batched vector observations [B, D]; one scalar for images."""
    return tuple(obs.shape[1:]) if obs.ndim == 2 else ()


class PolicyHead(NamedTuple):
    """The trained policy as training, evaluation, video and export all apply it."""

    network: nn.Module
    normalize_observations: bool

    def distribution(self, params: Any, obs_stats: RunningStats, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(mu [B, A], log_std [B, A], value [B]) of the pre-tanh Normal."""
        return self.network.apply(params, normalize_obs(obs, obs_stats, self.normalize_observations))

    def deterministic(self, policy_params: tuple, obs: jax.Array) -> jax.Array:
        """The executed action tanh(mu) [B, A] of `policy_params = (params, obs_stats)`."""
        params, obs_stats = policy_params
        return jnp.tanh(self.distribution(params, obs_stats, obs)[0])


# ----------------------------------------------------------------------------- advantages


def generalized_advantages(reward, value, done, last_value, gamma: float, lam: float, truncation=None):
    """GAE over [T, ...] arrays. `done` stops the bootstrap (the seed treats its step cap the same).
    Steps flagged in `truncation` (a time limit cut the episode; the next obs is already the next
    episode's) get no advantage and cut the chain, as in brax's PPO."""
    keep = jnp.ones_like(reward) if truncation is None else 1.0 - truncation

    def backward(carry, x):
        gae, next_value = carry
        r, v, d, k = x
        delta = (r + gamma * (1.0 - d) * next_value - v) * k
        gae = delta + gamma * lam * (1.0 - d) * gae
        return (gae, v), gae

    _, adv = jax.lax.scan(backward, (jnp.zeros_like(last_value), last_value), (reward, value, done, keep), reverse=True)
    return adv, adv + value


# ----------------------------------------------------------------------------- minibatches


def split_minibatches(data: Any, rng: jax.Array, how: str, num_minibatches: int) -> Any:
    """[T, num_envs, ...] leaves -> [num_minibatches, T * num_envs / num_minibatches, ...], each
    sample in exactly one minibatch; `how` is `PPOConfig.minibatch_split`."""
    steps, num_envs = jax.tree.leaves(data)[0].shape[:2]
    batch_size, m = steps * num_envs, num_minibatches
    if how == "global":
        perm = jax.random.permutation(rng, batch_size)
        split = lambda x: x.reshape((batch_size,) + x.shape[2:])[perm].reshape((m, batch_size // m) + x.shape[2:])  # noqa: E731
    else:
        order = jnp.argsort(jax.random.uniform(rng, (num_envs, steps)), axis=1)  # a permutation of its steps per env

        def split(x):
            by_env = jnp.swapaxes(x, 0, 1)  # env-major: merging env and step below keeps each env's samples in one block
            picked = jnp.take_along_axis(by_env, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)
            picked = picked.reshape((num_envs, m, steps // m) + x.shape[2:])
            return jnp.swapaxes(picked, 0, 1).reshape((m, num_envs * (steps // m)) + x.shape[2:])
    return jax.tree.map(lambda x: shard_env_axis(split(x), 1), data)


# ----------------------------------------------------------------------------- make_train


class PPO(NamedTuple):
    """The pure functions of one configured PPO run (see `make_train`)."""

    init: Callable[[jax.Array], TrainState]
    update: Callable[[TrainState], tuple[TrainState, dict]]
    update_chunk: Callable[[TrainState], tuple[TrainState, dict]]
    train: Callable[[jax.Array], tuple[TrainState, dict]]
    act: Callable[..., jax.Array]
    policy: PolicyHead
    num_updates: int
    steps_per_update: int  # env steps per update (per seed)
    updates_per_chunk: int
    num_envs: int


def make_train(cfg: PPOConfig, env: Any, network: nn.Module) -> PPO:
    """Build the PPO functions for a batched env (`env.reset(rngs)`/`env.step`, `num_envs` wide).

    `env` must be vmapped and auto-resetting; its action is `tanh(u)` in [-1, 1]^A. If its state
    carries `info["train_progress"]`, the trainer writes training progress in [0, 1] there before
    each step. `network.apply(params, obs) -> (mu [B, A], log_std [B, A], value [B])`.
    """
    if cfg.unrolls_per_update < 1:
        raise ConfigError(f"ppo.unrolls_per_update = {cfg.unrolls_per_update}; it must be >= 1")
    total_updates = num_updates(cfg)
    batch_size = steps_per_update(cfg)
    if batch_size % cfg.num_minibatches:
        raise ConfigError(
            f"ppo.num_envs * ppo.unroll_length * ppo.unrolls_per_update = {batch_size} is not divisible by "
            f"ppo.num_minibatches = {cfg.num_minibatches}"
        )
    if cfg.entropy_estimate not in ENTROPY_ESTIMATES:
        raise ConfigError(f"ppo.entropy_estimate = {cfg.entropy_estimate!r}; valid: {', '.join(ENTROPY_ESTIMATES)}")
    if cfg.rollout_obs not in ROLLOUT_OBS:
        raise ConfigError(f"ppo.rollout_obs = {cfg.rollout_obs!r}; valid: {', '.join(ROLLOUT_OBS)}")
    if cfg.minibatch_split not in MINIBATCH_SPLITS:
        raise ConfigError(f"ppo.minibatch_split = {cfg.minibatch_split!r}; valid: {', '.join(MINIBATCH_SPLITS)}")
    if cfg.minibatch_split == "per_env" and cfg.unroll_length % cfg.num_minibatches:
        raise ConfigError(
            f"ppo.minibatch_split = 'per_env' needs ppo.unroll_length = {cfg.unroll_length} divisible by ppo.num_minibatches = {cfg.num_minibatches}"
        )
    gradient_steps = total_updates * cfg.num_epochs * cfg.num_minibatches
    lr = optax.linear_schedule(cfg.learning_rate, 0.0, gradient_steps) if cfg.anneal_learning_rate else cfg.learning_rate
    clip = [optax.clip_by_global_norm(cfg.max_grad_norm)] if cfg.max_grad_norm > 0 else []
    optimizer = optax.chain(*clip, optax.adam(lr))

    def progress_of(update: jax.Array) -> jax.Array:
        return update.astype(jnp.float32) / total_updates

    head = PolicyHead(network, cfg.normalize_observations)

    def set_log_std(params: Any, std: jax.Array) -> Any:
        inner = dict(params["params"])
        if "log_std" not in inner:
            raise ConfigError("ppo.anneal_std overwrites a log-std parameter, and network.log_std='state' has none: "
                              "set ppo.anneal_std=false (or network.log_std=global|per_dim)")
        inner["log_std"] = jnp.full_like(inner["log_std"], jnp.log(std))
        return {**params, "params": inner}

    def init(rng: jax.Array) -> TrainState:
        rng, net_rng, env_rng = jax.random.split(rng, 3)
        env_state = env.reset(jax.random.split(env_rng, cfg.num_envs))
        params = network.init(net_rng, env_state.obs[:1])
        if cfg.anneal_std:
            params = set_log_std(params, jnp.asarray(cfg.std_init))
        return TrainState(
            params=params,
            opt_state=optimizer.init(params),
            obs_stats=RunningStats.create(obs_stats_shape(env_state.obs)),
            return_stats=RunningStats.create(),
            running_return=jnp.zeros(cfg.num_envs),
            env_state=env_state,
            rng=rng,
            update=jnp.zeros((), jnp.int32),
        )

    def act(params: Any, obs_stats: RunningStats, obs: jax.Array, rng: jax.Array | None):
        """(u, executed tanh(u), log_prob, value); deterministic (u = mu) when rng is None."""
        mu, log_std, value = head.distribution(params, obs_stats, obs)
        u = mu if rng is None else mu + jnp.exp(log_std) * jax.random.normal(rng, mu.shape)
        return u, jnp.tanh(u), squashed_log_prob(u, mu, log_std), value

    # --- rollout: unrolls_per_update unrolls of unroll_length steps of every env under lax.scan
    def rollout(state: TrainState) -> tuple[TrainState, Transition, jax.Array]:
        """(state, trajectory [K, T, num_envs, ...], value after each unroll [K, num_envs])."""
        progress = jnp.full((cfg.num_envs,), progress_of(state.update))

        def step(carry, _):
            env_state, rng = carry
            rng, act_rng = jax.random.split(rng)
            u, squashed, log_prob, value = act(state.params, state.obs_stats, env_state.obs, act_rng)
            if TRAIN_PROGRESS in env_state.info:  # the curriculum channel (module docstring)
                env_state = env_state.replace(info={**env_state.info, TRAIN_PROGRESS: progress.astype(env_state.info[TRAIN_PROGRESS].dtype)})
            next_state = env.step(env_state, squashed)
            stored = store_obs(env_state.obs, cfg.rollout_obs)
            transition = Transition(
                obs=stored,
                u=u,
                log_prob=log_prob,
                value=value,
                reward=next_state.reward,
                done=next_state.done,
                truncation=next_state.info.get("truncation", jnp.zeros_like(next_state.done)).astype(next_state.done.dtype),
                episode=dict(next_state.metrics),
                obs_storage_error=(storage_error(stored, env_state.obs) if cfg.rollout_obs != "float32"
                                   else jnp.zeros_like(next_state.reward)),
            )
            return (next_state, rng), transition

        def unroll(carry, _):
            (env_state, rng), traj = jax.lax.scan(step, carry, None, cfg.unroll_length)
            _, _, _, last_value = act(state.params, state.obs_stats, env_state.obs, None)
            return (env_state, rng), (traj, last_value)

        carry = (state.env_state, state.rng)
        if cfg.unrolls_per_update == 1:  # no scan of length 1: the program (and its results) as before the option
            (env_state, rng), out = unroll(carry, None)
            traj, last_value = jax.tree.map(lambda x: x[None], out)
        else:
            (env_state, rng), (traj, last_value) = jax.lax.scan(unroll, carry, None, cfg.unrolls_per_update)
        return state.replace(env_state=env_state, rng=rng), traj, last_value

    def merge_unrolls(x: jax.Array) -> jax.Array:
        """[K, T, num_envs, ...] -> [T, num_envs * K, ...]: each unroll of each env one column (env-major,
        so a device's envs stay one block when the env axis is sharded)."""
        return shard_env_axis(jnp.moveaxis(x, 0, 2).reshape((x.shape[1], x.shape[2] * x.shape[0]) + x.shape[3:]), 1)

    # --- loss on one minibatch
    def loss_fn(params, obs_stats, batch, rng):
        obs, u, old_log_prob, old_value, adv, ret = batch
        mu, log_std, value = head.distribution(params, obs_stats, load_obs(obs))
        log_prob = squashed_log_prob(u, mu, log_std)
        ratio = jnp.exp(log_prob - old_log_prob)
        policy_loss = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
        if cfg.value_clip > 0:
            value_clipped = old_value + jnp.clip(value - old_value, -cfg.value_clip, cfg.value_clip)
            value_loss = 0.5 * jnp.mean(jnp.maximum(jnp.square(value - ret), jnp.square(value_clipped - ret)))
        else:
            value_loss = 0.5 * jnp.mean(jnp.square(value - ret))
        entropy = jnp.mean(normal_entropy(log_std) if cfg.entropy_estimate == "normal" else squashed_entropy(mu, log_std, rng))
        loss = policy_loss + value_loss - cfg.entropy_coef * entropy
        stats = dict(
            policy_loss=policy_loss,
            value_loss=value_loss,
            entropy=entropy,
            approx_kl=jnp.mean(old_log_prob - log_prob),
            clip_frac=jnp.mean(jnp.abs(ratio - 1.0) > cfg.clip_eps),
        )
        return loss, stats

    # --- one epoch: shuffle, then one gradient step per minibatch
    def epoch(params, opt_state, obs_stats, data, rng):
        shuffled = split_minibatches(data, rng, cfg.minibatch_split, cfg.num_minibatches)

        def minibatch_step(carry, batch_and_rng):
            params, opt_state = carry
            grads, stats = jax.grad(loss_fn, has_aux=True)(params, obs_stats, *batch_and_rng)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), stats

        rngs = jax.random.split(jax.random.fold_in(rng, 1), cfg.num_minibatches)  # the entropy samples (the shuffle keeps `rng`)
        (params, opt_state), stats = jax.lax.scan(minibatch_step, (params, opt_state), (shuffled, rngs), unroll=cfg.unroll_update)
        return params, opt_state, jax.tree.map(jnp.mean, stats)

    # --- update: rollout, advantages, epochs with approx-KL early stop
    def update(state: TrainState) -> tuple[TrainState, dict]:
        state, traj, last_value = rollout(state)
        reward = traj.reward * cfg.reward_scale  # [K, T, num_envs]
        return_stats, running_return = state.return_stats, state.running_return
        if cfg.normalize_rewards:

            def accumulate(ret, x):
                r, d = x
                ret = ret * cfg.gamma * (1.0 - d) + r
                return ret, ret

            in_time_order = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731  the unrolls follow one another
            running_return, returns_seen = jax.lax.scan(accumulate, running_return, (in_time_order(reward), in_time_order(traj.done)))
            return_stats = return_stats.update(returns_seen)
            reward = reward / return_stats.std
        traj, reward = jax.tree.map(merge_unrolls, (traj, reward))
        last_value = shard_env_axis(jnp.moveaxis(last_value, 0, 1).reshape(-1), 0)
        adv, ret = generalized_advantages(reward, traj.value, traj.done, last_value, cfg.gamma, cfg.gae_lambda, traj.truncation)
        if cfg.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        obs_stats = state.obs_stats.update(load_obs(traj.obs)) if cfg.normalize_observations else state.obs_stats
        data = (traj.obs, traj.u, traj.log_prob, traj.value, adv, ret)  # [T, num_envs, ...]
        if cfg.inject_nan_at_update >= 0:
            poison = jnp.where(state.update == cfg.inject_nan_at_update, jnp.nan, 1.0)
            data = data[:4] + (data[4] * poison, data[5])

        def epoch_cond(carry):
            i, _, _, _, kl, _ = carry
            return (i < cfg.num_epochs) & ((cfg.kl_target <= 0) | (kl <= cfg.kl_target))

        def epoch_body(carry):
            i, params, opt_state, rng, _, _ = carry
            rng, epoch_rng = jax.random.split(rng)
            params, opt_state, stats = epoch(params, opt_state, obs_stats, data, epoch_rng)
            return i + 1, params, opt_state, rng, stats["approx_kl"], stats

        empty = dict(policy_loss=0.0, value_loss=0.0, entropy=0.0, approx_kl=0.0, clip_frac=0.0)
        empty = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), empty)
        rng, epochs_rng = jax.random.split(state.rng)
        carry = (jnp.zeros((), jnp.int32), state.params, state.opt_state, epochs_rng, jnp.zeros(()), empty)
        if cfg.unroll_update:
            for _ in range(cfg.num_epochs):
                keep_going = epoch_cond(carry)
                carry = jax.tree.map(lambda new, old: jnp.where(keep_going, new, old), epoch_body(carry), carry)
        else:
            carry = jax.lax.while_loop(epoch_cond, epoch_body, carry)
        epochs_run, params, opt_state, _, _, stats = carry
        next_update = state.update + 1
        std = exploration_std(cfg, progress_of(next_update))
        if cfg.anneal_std:
            params = set_log_std(params, std)
        finished = traj.done.sum()
        # means over the episodes that ended in this rollout (NaN when none did)
        episode = {f"train/{k}": jnp.where(finished > 0, jnp.sum(v * traj.done) / jnp.maximum(finished, 1), jnp.nan) for k, v in traj.episode.items()}
        metrics = {
            **{f"ppo/{k}": v for k, v in stats.items()},
            "ppo/epochs": epochs_run,
            "ppo/std": (jnp.exp(params["params"]["log_std"]) if "log_std" in params["params"]
                        else jnp.exp(head.distribution(params, obs_stats, load_obs(traj.obs[0]))[1])).mean(),
            "ppo/train_progress": progress_of(next_update),
            "train/reward_mean": traj.reward.mean(),
            "ppo/obs_storage_error": traj.obs_storage_error.max(),
            "train/episodes": finished,
            **episode,
        }
        new_state = state.replace(
            params=params,
            opt_state=opt_state,
            obs_stats=obs_stats,
            return_stats=return_stats,
            running_return=running_return,
            rng=rng,
            update=next_update,
        )
        return new_state, metrics

    def update_chunk(state: TrainState) -> tuple[TrainState, dict]:
        """`updates_per_chunk` updates; metrics averaged over the chunk (episode means weighted)."""
        state, metrics = jax.lax.scan(lambda s, _: update(s), state, None, cfg.updates_per_chunk, unroll=cfg.unroll_update)
        episodes = metrics["train/episodes"]
        out = {}
        for key, value in metrics.items():
            if key.startswith("train/") and key not in ("train/episodes", "train/reward_mean"):
                weighted = jnp.sum(jnp.where(episodes > 0, value, 0.0) * episodes)
                out[key] = jnp.where(episodes.sum() > 0, weighted / jnp.maximum(episodes.sum(), 1), jnp.nan)
            elif key == "train/episodes":
                out[key] = value.sum()
            else:
                out[key] = value.mean()
        out["ppo/finite"] = jnp.all(jnp.array([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(state.params)]))
        return state, out

    def train(rng: jax.Array) -> tuple[TrainState, dict]:
        """The whole run as one pure function (PureJaxRL style); `jax.vmap(train)` over seeds."""
        state = init(rng)
        return jax.lax.scan(lambda s, _: update(s), state, None, total_updates)

    return PPO(init, update, update_chunk, train, act, head, total_updates, batch_size, cfg.updates_per_chunk, cfg.num_envs)

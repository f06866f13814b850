"""Squashed-Gaussian PPO: the density, the schedules, GAE, and one real update."""

import math
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import flax.linen as nn
from scipy.stats import norm

from mjxlab.rl import ppo


@pytest.mark.parametrize("mu,std", [(0.0, 0.35), (0.8, 0.2), (-1.5, 0.1)])
def test_log_prob_matches_numerical_density_of_executed_action(mu, std):
    """d/da P(tanh(u) <= a), by central differences of the Normal CDF, is exp(log_prob)."""
    a = np.linspace(-0.97, 0.97, 41)
    h = 1e-4
    cdf = lambda x: norm.cdf((np.arctanh(x) - mu) / std)  # noqa: E731
    numeric = (cdf(a + h) - cdf(a - h)) / (2 * h)
    ours = np.exp(np.asarray(ppo.action_log_prob(jnp.asarray(a)[:, None], mu, math.log(std))))
    np.testing.assert_allclose(ours, numeric, rtol=2e-3, atol=1e-7)


def test_log_prob_integrates_to_one():
    a = np.linspace(-1, 1, 200001)[1:-1]
    p = np.exp(np.asarray(ppo.action_log_prob(jnp.asarray(a)[:, None], 0.3, math.log(0.35))))
    assert np.trapezoid(p, a) == pytest.approx(1.0, abs=2e-3)


def test_log_prob_of_several_dimensions_is_the_sum_of_their_densities():
    """Independent dimensions: the joint density of a 3-D action is the product of 1-D ones."""
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.95, 0.95, size=(7, 3))
    mu, log_std = rng.normal(size=3), np.log(rng.uniform(0.1, 0.6, size=3))
    joint = ppo.action_log_prob(jnp.asarray(a), jnp.asarray(mu), jnp.asarray(log_std))
    per_dim = sum(ppo.action_log_prob(jnp.asarray(a[:, d : d + 1]), mu[d], log_std[d]) for d in range(3))
    assert joint.shape == (7,)
    np.testing.assert_allclose(joint, per_dim, rtol=1e-5)


def test_u_and_action_forms_agree():
    u = jnp.linspace(-3, 3, 13)[:, None]
    via_u = ppo.squashed_log_prob(u, 0.2, jnp.log(0.3))
    via_a = ppo.action_log_prob(jnp.tanh(u), 0.2, jnp.log(0.3))
    np.testing.assert_allclose(via_u, via_a, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("mu,std", [(0.0, 0.35), (0.5, 1.0), (-1.0, 3.0)])
def test_squashed_entropy_is_the_executed_actions_entropy(mu, std):
    """The sampled estimate averages to the entropy of a = tanh(u), u ~ N(mu, std): by the change of
    variables -E[log p(a)] = integral N(u) (-log N(u) + log sech(u)^2) du, integrated numerically in float64."""
    u = np.linspace(mu - 12 * std, mu + 12 * std, 400001)
    density = norm.pdf(u, mu, std)
    log_sech_sq = 2 * math.log(2) - 2 * np.abs(u) - 2 * np.log1p(np.exp(-2 * np.abs(u)))
    numeric = np.trapezoid(density * (-norm.logpdf(u, mu, std) + log_sech_sq), u)
    keys = jax.random.split(jax.random.PRNGKey(0), 200_000)
    sampled = jax.vmap(lambda k: ppo.squashed_entropy(jnp.full((1,), mu), jnp.full((1,), math.log(std)), k))(keys)
    assert float(sampled.mean()) == pytest.approx(numeric, abs=0.02)


def test_squashed_entropy_bonus_stops_rewarding_a_wider_spread_once_tanh_saturates():
    """d/d log_std of the base Normal's entropy is 1 at every std (a bonus on it grows a learned std
    without bound); the executed action's entropy peaks and then falls."""
    keys = jax.random.split(jax.random.PRNGKey(1), 50_000)
    mean_entropy = lambda log_std: jax.vmap(lambda k: ppo.squashed_entropy(jnp.zeros(1), jnp.full((1,), log_std), k))(keys).mean()  # noqa: E731
    slope = lambda std: float(jax.grad(mean_entropy)(jnp.log(std)))  # noqa: E731
    assert float(jax.grad(lambda s: ppo.normal_entropy(jnp.full((1,), s)))(0.0)) == pytest.approx(1.0)
    assert slope(0.3) > 0.5 and slope(3.0) < -0.1


def test_exploration_schedule_follows_the_seed():
    cfg = ppo.PPOConfig()
    assert float(ppo.exploration_std(cfg, jnp.asarray(0.0))) == pytest.approx(0.35)
    assert float(ppo.exploration_std(cfg, jnp.asarray(0.08))) == pytest.approx(0.225)
    assert float(ppo.exploration_std(cfg, jnp.asarray(1.0))) == pytest.approx(0.10)


def test_running_stats_match_numpy():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=(5, 1000))
    stats = ppo.RunningStats.create()
    for row in x:
        stats = stats.update(jnp.asarray(row))
    assert float(stats.mean) == pytest.approx(x.mean(), rel=1e-4)
    assert float(stats.std) == pytest.approx(x.std(), rel=1e-3)


def test_running_stats_per_feature_of_vector_observations():
    """Vector observations [B, D] are normalised per feature (scales differ by 1000x here)."""
    rng = np.random.default_rng(1)
    x = rng.normal([0.0, 5.0, -3.0], [0.01, 1.0, 10.0], size=(4, 500, 3))
    stats = ppo.RunningStats.create(ppo.obs_stats_shape(jnp.zeros((8, 3))))
    for batch in x:
        stats = stats.update(jnp.asarray(batch))
    np.testing.assert_allclose(stats.mean, x.reshape(-1, 3).mean(0), rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(stats.std, x.reshape(-1, 3).std(0), rtol=2e-3)
    assert ppo.obs_stats_shape(jnp.zeros((8, 1, 4, 4))) == ()  # images: one scalar over all pixels


class _ToyEnv:
    """A batched A-dimensional env: obs is a target vector (as an image or flat), reward
    -mean|tanh(u) - target|; every step ends an episode. It reports the trainer's progress."""

    def __init__(self, n, action_size=1, pixels=True):
        self.n, self.action_size, self.pixels = n, action_size, pixels

    def _obs(self, target):
        return jnp.broadcast_to(target[:, :, None, None], (self.n, self.action_size, 2, 2)) if self.pixels else target

    def _targets(self, rngs):
        return jax.vmap(lambda r: jax.random.uniform(r, (self.action_size,), minval=-0.8, maxval=0.8))(rngs)

    def reset(self, rngs):
        from brax.envs.base import State

        target = self._targets(rngs)
        info = {"target": target, "train_progress": jnp.zeros(self.n), "rng": rngs}
        metrics = {"progress": jnp.zeros(self.n), "seen_progress": jnp.zeros(self.n)}
        return State(pipeline_state=None, obs=self._obs(target), reward=jnp.zeros(self.n), done=jnp.zeros(self.n), metrics=metrics, info=info)

    def step(self, state, action):
        target = state.info["target"]
        reward = -jnp.abs(action - target).mean(axis=-1)
        rng = jax.vmap(lambda r: jax.random.split(r)[0])(state.info["rng"])
        info = {**state.info, "target": self._targets(rng), "rng": rng}
        metrics = {"progress": -reward, "seen_progress": state.info["train_progress"]}
        return state.replace(obs=self._obs(info["target"]), reward=reward, done=jnp.ones(self.n), metrics=metrics, info=info)


class Net(nn.Module):
    """A tiny policy for the 1-D toy: mu = w * mean(obs) + b, same for the value."""

    @nn.compact
    def __call__(self, obs):
        x = obs.reshape((obs.shape[0], -1)).mean(axis=1, keepdims=True)
        mu = nn.Dense(1, kernel_init=nn.initializers.zeros)(x)
        value = nn.Dense(1)(x)[:, 0]
        log_std = self.param("log_std", nn.initializers.constant(math.log(0.35)), (1,))
        return mu, jnp.broadcast_to(log_std, mu.shape), value


def test_gae_matches_a_hand_computation():
    # T=3, a done at t=1: A_2 = r2 + g*last - v2; A_1 = r1 - v1; A_0 = r0 + g*v1 - v0 + g*l*A_1
    g, lam = 0.995, 0.95
    r, v, d, last = [1.0, 2.0, 3.0], [0.5, 0.4, 0.3], [0.0, 1.0, 0.0], 0.2
    a2 = 3.0 + g * 0.2 - 0.3
    a1 = 2.0 - 0.4
    a0 = 1.0 + g * 0.4 - 0.5 + g * lam * a1
    adv, ret = ppo.generalized_advantages(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), g, lam)
    np.testing.assert_allclose(adv, [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret, np.array([a0, a1, a2]) + np.array(v), rtol=1e-6)


def test_gae_gives_truncated_steps_no_advantage_and_cuts_the_chain():
    # a time limit cut the episode at t=1 (done and truncated): no advantage there, and t=0 does
    # not bootstrap through it into the next episode's values
    g, lam = 0.99, 0.9
    r, v, d, tr, last = [1.0, 2.0, 3.0], [0.5, 0.4, 0.3], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], 0.2
    adv, _ = ppo.generalized_advantages(*map(jnp.asarray, (r, v, d, last)), g, lam, truncation=jnp.asarray(tr))
    a2 = 3.0 + g * 0.2 - 0.3
    a0 = 1.0 + g * 0.4 - 0.5  # the chain from t=1 is cut (A_1 = 0)
    np.testing.assert_allclose(adv, [a0, 0.0, a2], rtol=1e-6)


@pytest.fixture(scope="module")
def toy_run():
    cfg = ppo.PPOConfig(num_envs=64, unroll_length=4, num_minibatches=4, total_env_steps=64 * 4 * 60, updates_per_chunk=60,
                        anneal_std=False, entropy_coef=0.0, learning_rate=3e-3)
    fns = ppo.make_train(cfg, _ToyEnv(64), Net())
    state = fns.init(jax.random.PRNGKey(0))
    first = jax.jit(fns.update)(state)[1]
    state, metrics = jax.jit(fns.update_chunk)(state)
    return cfg, fns, first, state, metrics


def test_ppo_learns_the_toy_task(toy_run):
    cfg, fns, first, state, metrics = toy_run
    # reward is -|tanh(u) - target|: it must improve well beyond the untrained policy
    assert float(metrics["train/reward_mean"]) > float(first["train/reward_mean"]) + 0.1
    assert bool(metrics["ppo/finite"])


def test_kl_early_stop_cuts_epochs():
    cfg = ppo.PPOConfig(num_envs=64, unroll_length=4, num_minibatches=4, total_env_steps=64 * 4 * 4, kl_target=1e-9, learning_rate=1e-2)
    fns = ppo.make_train(cfg, _ToyEnv(64), Net())
    _, metrics = jax.jit(fns.update)(fns.init(jax.random.PRNGKey(1)))
    assert int(metrics["ppo/epochs"]) == 1  # one epoch runs, its KL exceeds the target, the loop stops
    cfg_off = ppo.PPOConfig(num_envs=64, unroll_length=4, num_minibatches=4, total_env_steps=64 * 4 * 4, kl_target=0.0)
    fns = ppo.make_train(cfg_off, _ToyEnv(64), Net())
    _, metrics = jax.jit(fns.update)(fns.init(jax.random.PRNGKey(1)))
    assert int(metrics["ppo/epochs"]) == 5


def test_unrolled_update_equals_looped_update():
    base = dict(num_envs=16, unroll_length=4, num_minibatches=2, total_env_steps=16 * 4 * 3, updates_per_chunk=2)
    out = []
    for unroll in (False, True):
        fns = ppo.make_train(ppo.PPOConfig(**base, unroll_update=unroll), _ToyEnv(16), Net())
        state, _ = jax.jit(fns.update_chunk)(fns.init(jax.random.PRNGKey(3)))
        out.append(state.params)
    for a, b in zip(jax.tree.leaves(out[0]), jax.tree.leaves(out[1])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_std_is_annealed_and_progress_reaches_the_env():
    cfg = ppo.PPOConfig(num_envs=16, unroll_length=4, num_minibatches=2, total_env_steps=16 * 4 * 10, updates_per_chunk=10,
                        std_anneal_end=0.5)
    fns = ppo.make_train(cfg, _ToyEnv(16), Net())
    state, _ = jax.jit(fns.update_chunk)(fns.init(jax.random.PRNGKey(0)))
    assert float(jnp.exp(state.params["params"]["log_std"][0])) == pytest.approx(0.10, rel=1e-4)
    update = jax.jit(fns.update)
    state1, m1 = update(fns.init(jax.random.PRNGKey(0)))
    assert float(jnp.exp(state1.params["params"]["log_std"][0])) == pytest.approx(0.35 + (0.1 - 0.35) * 0.1 / 0.5, rel=1e-4)
    # the curriculum channel: the env saw progress 0.0 during the first update, 0.1 during the second
    assert float(m1["train/seen_progress"]) == 0.0
    assert float(update(state1)[1]["train/seen_progress"]) == pytest.approx(0.1)


@pytest.mark.parametrize("log_std", ["global", "per_dim", "state"])
def test_ppo_learns_a_three_dimensional_action_from_vector_observations(log_std):
    """Any action size, vector observations (MLP), each log-std mode, separate trunks."""
    from mjxlab.nets.actor_critic import ActorCritic, NetworkConfig

    net = ActorCritic.from_config(NetworkConfig(kind="mlp", hidden=(32,), activation="tanh", shared_trunk=False,
                                                value_hidden=(16,), log_std=log_std), action_size=3)
    cfg = ppo.PPOConfig(num_envs=64, unroll_length=4, num_minibatches=4, total_env_steps=64 * 4 * 40, updates_per_chunk=40,
                        anneal_std=log_std != "state", std_init=0.3, entropy_coef=0.0, learning_rate=3e-3,
                        normalize_observations=True)
    fns = ppo.make_train(cfg, _ToyEnv(64, action_size=3, pixels=False), net)
    state = fns.init(jax.random.PRNGKey(0))
    assert state.obs_stats.mean.shape == (3,)
    first = jax.jit(fns.update)(state)[1]
    _, metrics = jax.jit(fns.update_chunk)(state)
    assert float(metrics["train/reward_mean"]) > float(first["train/reward_mean"]) + 0.1


def test_annealing_a_state_dependent_std_is_refused_by_name():
    from mjxlab.config import ConfigError
    from mjxlab.nets.actor_critic import ActorCritic, NetworkConfig

    net = ActorCritic.from_config(NetworkConfig(kind="mlp", hidden=(8,), log_std="state"), action_size=2)
    fns = ppo.make_train(ppo.PPOConfig(num_envs=8, unroll_length=2, num_minibatches=2), _ToyEnv(8, 2, pixels=False), net)
    with pytest.raises(ConfigError, match="ppo.anneal_std"):
        fns.init(jax.random.PRNGKey(0))


@pytest.mark.parametrize("log_std", ["global", "state"])
def test_a_mirrored_net_turns_the_other_way_on_the_mirrored_frame_and_goes_straight_on_a_symmetric_one(log_std):
    from mjxlab.config import ConfigError
    from mjxlab.nets.actor_critic import ActorCritic, NetworkConfig

    cfg = NetworkConfig(conv_features=(4,), conv_kernels=(3,), conv_strides=(2,), hidden=(16,), pool=2, log_std=log_std,
                        mirror=(-1.0, 1.0))  # a turn and a speed
    net = ActorCritic.from_config(cfg, action_size=2)
    frames = jax.random.uniform(jax.random.PRNGKey(0), (3, 1, 12, 16))
    params = net.init(jax.random.PRNGKey(1), frames)
    params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(jax.random.PRNGKey(2), p.shape), params)  # not near 0
    mu, log_std_x, _ = net.apply(params, frames)
    mu_flip, log_std_flip, _ = net.apply(params, jnp.flip(frames, axis=-1))
    assert np.all(np.abs(np.asarray(mu)) > 1e-4)
    np.testing.assert_allclose(mu_flip, mu * jnp.array([-1.0, 1.0]), atol=1e-6)
    np.testing.assert_allclose(log_std_flip, log_std_x, atol=1e-6)
    symmetric = jnp.concatenate([frames[..., :8], jnp.flip(frames[..., :8], axis=-1)], axis=-1)
    assert float(jnp.abs(net.apply(params, symmetric)[0][:, 0]).max()) < 1e-6  # no turn on a mirror-symmetric frame
    with pytest.raises(ConfigError, match="one per dimension"):
        ActorCritic.from_config(cfg, action_size=1)
    with pytest.raises(ConfigError, match="network.mirror"):
        ActorCritic.from_config(NetworkConfig(kind="mlp", mirror=(-1.0,)))


def test_time_limit_stops_as_at_the_end_with_a_final_checkpoint(tmp_path):
    from mjxlab.run import loop as loop_lib
    from mjxlab.run.checkpoint import Checkpointer
    from mjxlab.run.rundir import RunDir

    cfg = ppo.PPOConfig(num_envs=8, unroll_length=2, num_minibatches=2, total_env_steps=8 * 2 * 6, updates_per_chunk=1)
    fns = ppo.make_train(cfg, _ToyEnv(8), Net())
    run = RunDir.create(tmp_path, "toy", cfg)
    loop = loop_lib.LoopConfig(eval_every_chunks=0, checkpoint_every_chunks=100, progress_bar=False, time_limit_s=1e-6)
    state, summary = loop_lib.train_ppo(fns, loop, run)
    # the first chunk passes the limit: one update done, saved as the final checkpoint, not six
    assert int(state.update[0]) == 1 and summary["stopped_at_time_limit_s"] == 1e-6
    assert [r["update"] for r in run.read_metrics()] == [1]
    ckpt = Checkpointer(run.checkpoints)
    assert ckpt.latest_step() == 8 * 2  # checkpoints are numbered in the job's step unit: env steps
    ckpt.close()


@pytest.mark.parametrize("how", ["global", "per_env"])
def test_minibatches_hold_every_sample_once(how):
    steps, envs, m = 8, 6, 4
    sample = jnp.arange(steps * envs).reshape(steps, envs)  # sample id = t * envs + env
    env_of = jnp.broadcast_to(jnp.arange(envs), (steps, envs))
    ids, env_ids = ppo.split_minibatches((sample, env_of), jax.random.PRNGKey(0), how, m)
    assert ids.shape == (m, steps * envs // m)
    assert sorted(np.asarray(ids).ravel().tolist()) == list(range(steps * envs))
    np.testing.assert_array_equal(env_ids, np.asarray(ids) % envs)  # leaves stay aligned
    if how == "per_env":  # every minibatch: every env, at steps // m of its steps
        for mb in np.asarray(env_ids):
            assert np.bincount(mb, minlength=envs).tolist() == [steps // m] * envs


def test_per_env_minibatches_learn_the_toy_task_too(toy_run):
    cfg, _, first, _, metrics = toy_run
    fns = ppo.make_train(replace(cfg, minibatch_split="per_env"), _ToyEnv(64), Net())
    _, per_env = jax.jit(fns.update_chunk)(fns.init(jax.random.PRNGKey(0)))
    assert float(per_env["train/reward_mean"]) > float(first["train/reward_mean"]) + 0.1
    assert abs(float(per_env["train/reward_mean"]) - float(metrics["train/reward_mean"])) < 0.05  # as good as the global split
    with pytest.raises(ValueError, match="minibatch_split"):
        ppo.make_train(replace(cfg, minibatch_split="by_time"), _ToyEnv(64), Net())


def test_several_unrolls_per_update_follow_one_another_with_one_policy_and_learn(toy_run):
    cfg, _, first, _, metrics = toy_run
    two = replace(cfg, unroll_length=2, unrolls_per_update=2)
    fns_two = ppo.make_train(two, _ToyEnv(64), Net())
    fns_one = ppo.make_train(replace(cfg, unroll_length=4), _ToyEnv(64), Net())
    assert fns_two.steps_per_update == fns_one.steps_per_update == 64 * 4  # brax: batch_size * num_minibatches = num_envs * 2
    assert fns_two.num_updates == fns_one.num_updates
    after_two, _ = jax.jit(fns_two.update)(fns_two.init(jax.random.PRNGKey(0)))
    after_one, _ = jax.jit(fns_one.update)(fns_one.init(jax.random.PRNGKey(0)))
    # 2 unrolls of 2 steps act as one of 4 (same policy, same action noise), so the envs end where they would
    np.testing.assert_array_equal(after_two.env_state.info["rng"], after_one.env_state.info["rng"])
    np.testing.assert_allclose(after_two.env_state.obs, after_one.env_state.obs)
    _, learned = jax.jit(fns_two.update_chunk)(fns_two.init(jax.random.PRNGKey(0)))
    assert float(learned["train/reward_mean"]) > float(first["train/reward_mean"]) + 0.1
    with pytest.raises(ValueError, match="unrolls_per_update"):
        ppo.make_train(replace(cfg, unrolls_per_update=0), _ToyEnv(64), Net())


class _CameraToyEnv(_ToyEnv):
    """The toy with 8-bit camera observations: the target mapped to [0, 1] and rounded to k/255 as
    the lane camera rounds its pixels."""

    def _obs(self, target):
        return jnp.round(jnp.clip((super()._obs(target) + 1.0) / 2.0, 0.0, 1.0) * 255.0) * (1.0 / 255.0)


def test_8_bit_observations_kept_as_uint8_reach_the_network_unchanged():
    """`ppo.rollout_obs=uint8_levels` keeps a quarter of the rollout's bytes and hands the network a
    camera's k/255 observations back unchanged (on this net: the same parameters to the bit; a larger
    net's update may be fused differently by XLA, docs/performance.md); other floats are reported."""
    base = ppo.PPOConfig(num_envs=16, unroll_length=4, num_minibatches=2, total_env_steps=16 * 4 * 4, updates_per_chunk=2)
    runs = {}
    for how in ppo.ROLLOUT_OBS:
        fns = ppo.make_train(replace(base, rollout_obs=how), _CameraToyEnv(16), Net())
        runs[how] = jax.jit(fns.update_chunk)(fns.init(jax.random.PRNGKey(2)))
    (as_float, float_metrics), (as_uint8, uint8_metrics) = runs["float32"], runs["uint8_levels"]
    for a, b in zip(jax.tree.leaves(as_float.params), jax.tree.leaves(as_uint8.params)):
        np.testing.assert_array_equal(a, b)
    assert float(uint8_metrics["ppo/obs_storage_error"]) == 0.0 == float(float_metrics["ppo/obs_storage_error"])
    assert ppo.store_obs(jnp.zeros((16, 1, 2, 2)), "uint8_levels").dtype == jnp.uint8

    fns = ppo.make_train(replace(base, rollout_obs="uint8_levels"), _ToyEnv(16), Net())  # raw floats in [-0.8, 0.8]
    _, metrics = jax.jit(fns.update)(fns.init(jax.random.PRNGKey(2)))
    assert float(metrics["ppo/obs_storage_error"]) > 0.1  # the negative targets were clipped to 0: the metric says so
    with pytest.raises(ValueError, match="rollout_obs"):
        ppo.make_train(replace(base, rollout_obs="uint16"), _ToyEnv(16), Net())

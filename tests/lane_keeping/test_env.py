"""The JAX env: physics invariants of both backends, and parity with the numpy LaneSim."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxlab.tasks.lane_keeping.env import LaneEnvConfig, LaneKeepingEnv
from mjxlab_deploy.lanesim import LaneSim


def drive(env, commands, spawn=0, train_progress=None):
    """Run a fixed list of tanh(u) actions from a spawn, at the final steering limit (90) unless a
    training progress is given; returns poses, rewards, done, obs and the first state."""
    state = env.reset_at(jax.random.PRNGKey(0), jnp.asarray(spawn))
    if train_progress is not None:
        state = state.replace(info={**state.info, "train_progress": jnp.asarray(train_progress, jnp.float32)})

    def body(s, a):
        n = env.step(s, a[None])
        x, y, yaw = env.pose(n)
        return n, (jnp.stack([x, y, yaw]), n.reward, n.done, n.obs)

    _, (poses, rewards, dones, obs) = jax.jit(lambda s, c: jax.lax.scan(body, s, c))(state, jnp.asarray(commands, jnp.float32))
    return np.asarray(poses), np.asarray(rewards), np.asarray(dones), np.asarray(obs), state


@pytest.fixture(scope="module")
def kinematic_env():
    return LaneKeepingEnv(LaneEnvConfig(backend="kinematic"))


def test_kinematic_robot_drives_15_mm_per_step_and_turns_at_the_commanded_rate(kinematic_env):
    poses, _, _, _, state = drive(kinematic_env, [0.0] * 5 + [1 / 3] * 5)
    step = np.hypot(*np.diff(poses[:5, :2], axis=0).T)
    np.testing.assert_allclose(step, 15.0, rtol=1e-4)  # 150 mm/s for 100 ms
    turn = np.degrees(np.diff(poses[5:, 2]))
    np.testing.assert_allclose(turn, 3.0, rtol=1e-3)  # int(90 * 1/3) = 30 deg/s for 100 ms


def test_steering_limit_curriculum_is_the_envs_own(kinematic_env):
    """45 -> 90 deg/s over the first 10% of training, read from the trainer's progress; 90 after."""
    limit = lambda p: float(kinematic_env.steering_limit(jnp.asarray(p)))  # noqa: E731
    assert (limit(0.0), limit(0.05), limit(0.1), limit(0.7), limit(1.0)) == pytest.approx((45.0, 67.5, 90.0, 90.0, 90.0))
    poses, _, _, _, state = drive(kinematic_env, [1.0] * 3, train_progress=0.0)
    np.testing.assert_allclose(np.degrees(np.diff(poses[:, 2])), 4.5, rtol=1e-3)  # full lock at 45 deg/s
    assert float(state.info["train_progress"]) == 0.0
    _, _, _, _, fresh = drive(kinematic_env, [])
    assert float(fresh.info["train_progress"]) == 1.0  # no trainer: evaluation drives at the final limit


def test_jax_env_matches_the_numpy_robot_side_simulator(kinematic_env):
    """Same spawn, same commands: same poses, rewards, done and pixels in JAX and in LaneSim."""
    rng = np.random.default_rng(0)
    commands = np.clip(rng.normal(0.05, 0.2, size=60), -1, 1)
    poses, rewards, dones, obs, state0 = drive(kinematic_env, commands, spawn=2)
    sim = LaneSim(kinematic_env.world, steer_limit_deg=90.0, max_steps=kinematic_env.max_steps)
    sim.reset(2)
    sim_first = sim.gray_frame()
    np.testing.assert_allclose(np.asarray(state0.obs[0]) * 255, sim_first, atol=1.01)
    for k, a in enumerate(commands):
        sim.set_speed(150, int(np.clip(a * 90, -90, 90)))
        sim.advance(100)
        np.testing.assert_allclose([sim.x, sim.y], poses[k, :2], atol=0.05)
        assert sim.last_info["reward"] == pytest.approx(float(rewards[k]), abs=1e-3)
        assert sim.episode_done == bool(dones[k])
        if sim.episode_done:
            break
    # the camera frame rendered by numpy at the same pose equals the JAX observation
    sim.reset(2)
    np.testing.assert_allclose(np.asarray(obs[0, 0]) * 255, _frame_after(sim, commands[:1]), atol=1.01)


def _frame_after(sim, commands):
    for a in commands:
        sim.set_speed(150, int(np.clip(a * 90, -90, 90)))
        sim.advance(100)
    return sim.gray_frame()


def test_mjx_robot_tracks_the_kinematic_model():
    """MJX physics (contacts, wheel servos) drives and turns as the kinematic twin, step by step.

    Two faults this has caught: casters that scrubbed (MuJoCo combines condim and friction by max
    unless a geom has priority: full lock turned 8.7 deg/s for 90), and wheels so light against
    their servo at 5 ms steps that the yaw rang (per-step turns of -0.4 to 8 deg for a steady 3).
    """
    env = LaneKeepingEnv(LaneEnvConfig(backend="mjx"))
    poses, _, _, _, _ = drive(env, [0.0] * 10 + [1 / 3] * 10 + [1.0] * 10)
    step_mm = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    np.testing.assert_allclose(step_mm, 15.0, rtol=0.02)  # 150 mm/s for 100 ms
    turn = np.degrees(np.diff(np.unwrap(poses[:, 2])))  # turn[k]: from step k to k + 1
    np.testing.assert_allclose(turn[10:19], 3.0, atol=0.1)  # 30 deg/s, after the first step of the change
    np.testing.assert_allclose(turn[20:29], 9.0, atol=0.15)  # full lock: 90 deg/s


def test_rewind_restarts_a_failed_training_episode_at_the_entry_of_an_earlier_box(kinematic_env):
    """env.rewind_boxes=2: a robot that drives straight off the first bend starts again where it
    entered the box two before the one it failed in, with the rules counting from that box, and the
    new episode is marked a rewind; off by default."""
    from mjxlab.envs.wrappers import AutoReset

    env = AutoReset(LaneKeepingEnv(LaneEnvConfig(backend="kinematic", rewind_boxes=2, rewind_prob=1.0)))
    state = env.env.reset_at(jax.random.PRNGKey(0), jnp.asarray(0))  # outer lane, box 0, heading +x: the bend starts at box 3

    def body(s, _):
        n = env.step(s, jnp.zeros((1,)))
        x, y, yaw = env.env.pose(n)
        return n, (jnp.stack([x, y, yaw]), n.done, n.info["failure_box"], n.info["rules"]["spawn_idx"], n.metrics["departed"],
                   n.info["rewound"])

    _, (poses, dones, boxes, spawn_idx, departed, rewound) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=200))(state)
    poses, dones, boxes, spawn_idx = map(np.asarray, (poses, dones, boxes, spawn_idx))
    end = int(np.argmax(dones > 0))
    assert dones[end] and float(departed[end]) == 1.0, "driving straight leaves the lane at the bend"
    # the state returned at `end` is already the next episode's (AutoReset); the failure box is the last one entered
    failed_in = int(boxes[end - 1])
    target = failed_in - 2
    entered_at = int(np.argmax(boxes == target))  # the step the robot entered `target`
    assert int(spawn_idx[end]) == target
    np.testing.assert_allclose(poses[end], poses[entered_at], atol=1e-3)
    assert int(boxes[end]) == target
    assert bool(rewound[end]) and not bool(rewound[end - 1]), "the new episode is marked a rewind (train/rewound)"

    assert "box_entries" not in kinematic_env.reset(jax.random.PRNGKey(0)).info, "off by default: the seed's resets, bit for bit"


def test_truncate_at_flags_laps_and_the_step_cap_as_time_limits_and_nothing_else(kinematic_env):
    """env.truncate_at: the ends it names set info["truncation"] (PPO bootstraps through them), a
    departure stays terminal; the default sets no such key (the seed's: every end is terminal)."""
    from mjxlab.errors import ConfigError

    def first_end(env, primed_for_lap=False, steps=200):
        state = env.reset_at(jax.random.PRNGKey(0), jnp.asarray(0))  # outer lane, box 0, heading +x
        if primed_for_lap:  # every box but the next one already visited: entering box 1 completes the lap
            rules = {**state.info["rules"], "n_visited": env.geometry.num_boxes[0] - 1}
            state = state.replace(info={**state.info, "rules": rules})

        def body(s, _):
            n = env.step(s, jnp.zeros((1,)))
            return n, (n.done, n.info["truncation"], n.metrics["lap_complete"], n.metrics["departed"])

        _, out = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(state)
        done, truncation, lap, departed = map(np.asarray, out)
        end = int(np.argmax(done > 0))
        assert done[end], "the episode ends within the scan"
        return end, float(truncation[end]), float(lap[end]), float(departed[end]), float(truncation[:end].max(initial=0))

    both = LaneKeepingEnv(LaneEnvConfig(backend="kinematic", truncate_at=("step_cap", "lap")))
    end, truncation, _, departed, before = first_end(both)
    assert departed == 1.0 and truncation == 0.0 and before == 0.0, "driving straight off the bend is a departure: terminal"
    end, truncation, lap, _, before = first_end(both, primed_for_lap=True)
    assert lap == 1.0 and truncation == 1.0 and before == 0.0 and end < 30

    cap_only = LaneKeepingEnv(LaneEnvConfig(backend="kinematic", truncate_at=("step_cap",)), max_steps=10)
    assert first_end(cap_only)[:2] == (9, 1.0), "the 10th step hits the cap: a time limit"

    assert "truncation" not in kinematic_env.reset(jax.random.PRNGKey(0)).info
    with pytest.raises(ConfigError, match=r"env.truncate_at .*unknown \['laps'\]; valid: step_cap, lap"):
        LaneKeepingEnv(LaneEnvConfig(backend="kinematic", truncate_at=("laps",)))

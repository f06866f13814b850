"""The scripted reach task for phase 3b: a pusher point reaches the object an instruction names.

Task. A pusher (the end-effector point) starts at a random point above the table; the instruction
is "reach the heaviest object" or "reach the lightest object" (uniform), so the target depends on
physics that the images do not show. Each control step the 6-d action in [-1, 1] moves the pusher
by `max_step * action[:3]` (clipped to the workspace); action[3:6] are reserved (gripper /
orientation in grasp and push tasks) and the demonstrator keeps them at 0.

Success: after `horizon` steps the pusher is within `success_radius` (2 cm) of the target
object's surface (its exact SDF, tabletop/sdf.py, at the pusher point, < 2 cm).

Limits: the pusher is kinematic (it does not collide with or move objects), so reach needs no
physics step; grasp and push, which do, are not scripted here.

The demonstrator is a pure function of ground truth: action = clip((target - pusher) / max_step)
towards the target's top-centre point, zeros for the reserved dims. Training states come from
its rollouts with exploration noise on the executed action (labels stay the clean expert action,
as in DART), so the policy also sees states off the nominal path.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from mjxlab.tasks.tabletop import scenes as scenes_lib
from mjxlab.tasks.tabletop import sdf as sdf_lib

ACTION_DIM = 6


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    horizon: int = 12  # control steps per episode
    max_step: float = 0.05  # m moved per step at |action| = 1
    success_radius: float = 0.02  # m from the target's surface
    start_low: tuple[float, float, float] = (-0.25, -0.25, 0.15)  # pusher start box (m, world)
    start_high: tuple[float, float, float] = (0.25, 0.25, 0.30)
    workspace_low: tuple[float, float, float] = (-0.4, -0.4, 0.0)
    workspace_high: tuple[float, float, float] = (0.4, 0.4, 0.4)
    exploration_noise: float = 0.3  # std of the noise added to executed demo actions


def target_slot(obj: scenes_lib.Objects, instruction: jax.Array) -> jax.Array:
    """Slot of the heaviest (instruction 0) or lightest (1) existing object."""
    heaviest = jnp.argmax(jnp.where(obj.exists, obj.mass, -jnp.inf))
    lightest = jnp.argmin(jnp.where(obj.exists, obj.mass, jnp.inf))
    return jnp.where(instruction == 0, heaviest, lightest)


def target_point(obj: scenes_lib.Objects, slot: jax.Array) -> jax.Array:
    """The top-centre point of an object (world frame)."""
    top = scenes_lib.half_height(obj.shape[slot], obj.size[slot])
    return obj.pos[slot] + jnp.array([0.0, 0.0, 1.0]) * top


def expert_action(cfg: ReachConfig, pusher: jax.Array, target: jax.Array) -> jax.Array:
    move = jnp.clip((target - pusher) / cfg.max_step, -1.0, 1.0)
    return jnp.concatenate([move, jnp.zeros(ACTION_DIM - 3)])


def step_pusher(cfg: ReachConfig, pusher: jax.Array, action: jax.Array) -> jax.Array:
    return jnp.clip(pusher + cfg.max_step * action[:3], jnp.array(cfg.workspace_low), jnp.array(cfg.workspace_high))


def distance_to_target(obj: scenes_lib.Objects, slot: jax.Array, pusher: jax.Array) -> jax.Array:
    return sdf_lib.sdf_world(obj.shape[slot], obj.size[slot], obj.pos[slot], obj.quat[slot], pusher)


def sample_start(cfg: ReachConfig, key: jax.Array) -> jax.Array:
    return jax.random.uniform(key, (3,), minval=jnp.array(cfg.start_low), maxval=jnp.array(cfg.start_high))


def sample_episode(cfg: ReachConfig, key: jax.Array, obj: scenes_lib.Objects) -> dict:
    """One scripted episode: instruction id, pusher states [T,3] and expert actions [T,6]."""
    k_ins, k_start, k_noise = jax.random.split(key, 3)
    ins = jax.random.randint(k_ins, (), 0, 2)
    target = target_point(obj, target_slot(obj, ins))
    noise = cfg.exploration_noise * jax.random.normal(k_noise, (cfg.horizon, ACTION_DIM))

    def step(pusher, eps):
        a = expert_action(cfg, pusher, target)
        return step_pusher(cfg, pusher, jnp.clip(a + eps, -1.0, 1.0)), (pusher, a)

    _, (states, actions) = jax.lax.scan(step, sample_start(cfg, k_start), noise)
    return {"instruction": ins, "pusher": states, "action": actions}


def rollout(cfg: ReachConfig, policy: Callable[[jax.Array], jax.Array], obj: scenes_lib.Objects,
            instruction: jax.Array, start: jax.Array) -> dict:
    """Closed loop: `policy(pusher) -> action [6]` drives the pusher for `horizon` steps.
    Returns the final distance to the target's surface (m) and success."""
    slot = target_slot(obj, instruction)
    final = jax.lax.fori_loop(0, cfg.horizon, lambda _, p: step_pusher(cfg, p, policy(p)), start)
    dist = distance_to_target(obj, slot, final)
    return {"distance": dist, "success": dist < cfg.success_radius}

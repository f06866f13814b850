"""Seed 004's reward, progress and termination rules (`torchTraining.py`), for numpy and JAX.

One step of bookkeeping for robots at (x, y, yaw) in mm and degrees, written with `xp.where` only
so the same function runs batched under `jax.jit` and on one robot in numpy. Order and constants
follow the seed exactly:

1. stuck: moved < 3 mm for 8 consecutive steps -> -3.25 and terminate (nothing else counts);
2. outside every box of the lane -> -1 per step, terminate after 15 consecutive steps;
3. inside a box: +5 for the next box in sequence (+100 more when the visited count reaches a
   multiple of 20), -2 per step inside an unvisited box out of order; the intersection box is
   unsigned (progress neither advances nor resets);
4. shaping 0.60 exp(-0.0035 |d|) / (1 + (dpsi / 15)^2) against the segment between the current
   and the next box centroids; steering cost -0.03 (delta / delta_max)^2; -1 once every 20 steps
   without progress; +1000 and done when every box has been visited (a lap);
5. the step cap (3000 training, 1500 evaluation) ends the episode on every path.

One rule is ours and off unless asked for (`stall_limit_steps` > 0): an episode also ends after
that many steps without reaching the next box. Under the seed's rules a robot that turns into the
wrong arm of the crossing drives round one lobe, through boxes it has already visited, until the
step cap: thousands of steps that teach nothing and an evaluation that says "no departure".
The two sparse bonuses (+100, +1000) are arguments, the seed's values by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .track import FAR_BOX

MAX_SHAPE = 0.60
SHAPE_KD = 0.0035  # 1/mm
HEAD_E0_DEG = 15.0
ANGLE_L2_COEF = 0.03
NEXT_BOX_REWARD = 5.0
MILESTONE_EVERY = 20
MILESTONE_REWARD = 100.0
WRONG_BOX_PENALTY = -2.0
OUTSIDE_STEP_PENALTY = -1.0
OUTSIDE_GRACE_STEPS = 15
STUCK_DIST_EPS = 3.0  # mm per step
STUCK_MAX_STEPS = 8
STUCK_PENALTY = -3.25
NO_PROGRESS_STEPS = 20
NO_PROGRESS_PENALTY = -1.0
LAP_REWARD = 1000.0
TRAIN_MAX_STEPS = 3000
EVAL_MAX_STEPS = 1500


@dataclass(frozen=True)
class LaneGeometry:
    """Boxes as arrays, optionally batched: corners [..., N, 4, 2], centroids [..., N, 2],
    intersection [..., 4, 2], num_boxes [...]. Lanes with fewer boxes are padded with boxes far
    away that nothing can enter, so lanes of different lengths batch together."""

    corners: Any
    centroids: Any
    intersection: Any
    num_boxes: Any

    @classmethod
    def stack(cls, boxes_list) -> "LaneGeometry":
        n_max = max(len(b) for b in boxes_list)
        far = FAR_BOX
        corners = np.stack([np.concatenate([b.corners, np.repeat(far[None], n_max - len(b), 0)]) for b in boxes_list])
        return cls(
            corners=corners.astype(np.float32),
            centroids=corners.mean(axis=2).astype(np.float32),
            intersection=np.stack([b.intersection for b in boxes_list]).astype(np.float32),
            num_boxes=np.array([len(b) for b in boxes_list], dtype=np.int32),
        )

    def select(self, xp, lane):
        """The geometry of lane index `lane` (an int or a batch of them)."""
        return LaneGeometry(*(xp.asarray(a)[lane] for a in (self.corners, self.centroids, self.intersection, self.num_boxes)))


def rule_state(xp, spawn_idx, x, y, num_boxes, shape=()):
    """Fresh bookkeeping for robots spawned in box `spawn_idx` (counts as visited, as in the seed)."""
    zeros = xp.zeros(shape, dtype=xp.int32)
    spawn_idx = xp.asarray(spawn_idx, dtype=xp.int32) + zeros
    return dict(
        spawn_idx=spawn_idx,
        next_idx=xp.mod(spawn_idx + 1, num_boxes),
        n_visited=zeros + 1,
        outside_steps=zeros,
        stuck_steps=zeros,
        step=zeros,
        last_progress_step=zeros,
        last_box_step=zeros,
        prev_x=xp.asarray(x, dtype=xp.float32) + xp.zeros(shape, dtype=xp.float32),
        prev_y=xp.asarray(y, dtype=xp.float32) + xp.zeros(shape, dtype=xp.float32),
        has_prev=xp.zeros(shape, dtype=bool),
    )


def inside_convex(xp, px, py, quads):
    """Point-in-quad for counter-clockwise convex quads [..., N, 4, 2]; points [...] -> [..., N]."""
    a = quads
    b = xp.roll(quads, -1, axis=-2)
    ex, ey = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    cross = ex * (py[..., None, None] - a[..., 1]) - ey * (px[..., None, None] - a[..., 0])
    return xp.all(cross >= 0.0, axis=-1)


def angle_diff_deg(xp, a, b):
    d = xp.mod(a - b, 360.0)
    return xp.where(d >= 180.0, d - 360.0, d)


def signed_lateral_distance(xp, px, py, ax, ay, bx, by):
    """Signed distance (mm, left positive) of a point from segment a->b, as the seed computes it."""
    vx, vy = bx - ax, by - ay
    wx, wy = px - ax, py - ay
    t = xp.clip((wx * vx + wy * vy) / (vx * vx + vy * vy + 1e-9), 0.0, 1.0)
    cx, cy = ax + t * vx, ay + t * vy
    sign = xp.sign(vx * (py - ay) - vy * (px - ax))
    return sign * xp.hypot(px - cx, py - cy)


def shaping(xp, x, y, yaw_deg, ax, ay, bx, by):
    d = signed_lateral_distance(xp, x, y, ax, ay, bx, by)
    seg_yaw = xp.degrees(xp.arctan2(by - ay, bx - ax))
    heading_err = xp.abs(angle_diff_deg(xp, seg_yaw, yaw_deg))
    return MAX_SHAPE * xp.exp(-SHAPE_KD * xp.abs(d)) / (1.0 + (heading_err / HEAD_E0_DEG) ** 2)


def step(xp, rs: dict, geo: LaneGeometry, x, y, yaw_deg, steer_cmd_deg, steer_limit_deg, max_steps: int,
         stall_limit_steps: int = 0, milestone_reward: float = MILESTONE_REWARD, lap_reward: float = LAP_REWARD):
    """One step of the seed's bookkeeping (plus the stall rule when `stall_limit_steps` > 0).
    Returns (new state, reward, done, info)."""
    n_boxes = geo.num_boxes
    moved = xp.hypot(x - rs["prev_x"], y - rs["prev_y"])
    stuck_steps = xp.where(rs["has_prev"], xp.where(moved < STUCK_DIST_EPS, rs["stuck_steps"] + 1, 0), rs["stuck_steps"])
    is_stuck = stuck_steps >= STUCK_MAX_STEPS

    in_box = inside_convex(xp, x, y, geo.corners)  # [..., N]
    any_box = xp.any(in_box, axis=-1)
    box_idx = xp.argmax(in_box, axis=-1).astype(xp.int32)  # the first box containing the point
    in_inter = inside_convex(xp, x, y, geo.intersection[..., None, :, :])[..., 0] & ~any_box
    outside = ~any_box & ~in_inter & ~is_stuck
    normal_path = ~is_stuck & ~outside

    is_next = normal_path & any_box & (box_idx == rs["next_idx"])
    visited_box = xp.mod(box_idx - rs["spawn_idx"], n_boxes) < rs["n_visited"]
    wrong = normal_path & any_box & ~is_next & ~visited_box
    n_visited = rs["n_visited"] + is_next.astype(xp.int32)
    milestone = is_next & (xp.mod(n_visited, MILESTONE_EVERY) == 0)
    next_idx = xp.where(is_next, xp.mod(rs["next_idx"] + 1, n_boxes), rs["next_idx"])
    last_progress = xp.where(is_next, rs["step"], rs["last_progress_step"])

    cur_idx = xp.mod(next_idx - 1, n_boxes)
    a = xp.take_along_axis(geo.centroids, cur_idx[..., None, None], axis=-2)[..., 0, :]
    b = xp.take_along_axis(geo.centroids, next_idx[..., None, None], axis=-2)[..., 0, :]
    score = shaping(xp, x, y, yaw_deg, a[..., 0], a[..., 1], b[..., 0], b[..., 1])
    steer_cost = -ANGLE_L2_COEF * (steer_cmd_deg / xp.maximum(steer_limit_deg, 1e-6)) ** 2
    no_progress = normal_path & ((rs["step"] - last_progress) >= NO_PROGRESS_STEPS)
    last_progress = xp.where(no_progress, rs["step"], last_progress)
    lap = normal_path & (n_visited >= n_boxes)
    last_box_step = xp.where(is_next, rs["step"], rs["last_box_step"])
    stalled = (~is_stuck & (rs["step"] - last_box_step >= stall_limit_steps)) if stall_limit_steps > 0 else xp.zeros_like(lap)

    normal_reward = (
        NEXT_BOX_REWARD * is_next
        + milestone_reward * milestone
        + WRONG_BOX_PENALTY * wrong
        + score
        + steer_cost
        + NO_PROGRESS_PENALTY * no_progress
        + lap_reward * lap
    )
    reward = xp.where(is_stuck, STUCK_PENALTY, xp.where(outside, OUTSIDE_STEP_PENALTY, normal_reward))
    outside_steps = xp.where(outside, rs["outside_steps"] + 1, xp.where(normal_path, 0, rs["outside_steps"]))
    step_count = rs["step"] + 1
    departed = outside & (outside_steps >= OUTSIDE_GRACE_STEPS)
    truncated = step_count >= max_steps
    done = is_stuck | departed | lap | truncated | stalled

    keep = lambda new, old: xp.where(normal_path, new, old)  # noqa: E731  (stuck/outside paths return early)
    new_rs = dict(
        spawn_idx=rs["spawn_idx"],
        next_idx=keep(next_idx, rs["next_idx"]),
        n_visited=keep(n_visited, rs["n_visited"]),
        outside_steps=outside_steps,
        stuck_steps=stuck_steps,
        step=step_count,
        last_progress_step=keep(last_progress, rs["last_progress_step"]),
        last_box_step=keep(last_box_step, rs["last_box_step"]),
        prev_x=x * xp.ones_like(rs["prev_x"]),
        prev_y=y * xp.ones_like(rs["prev_y"]),
        has_prev=xp.ones_like(rs["has_prev"]),
    )
    info = dict(
        progress=new_rs["n_visited"].astype(xp.float32) / n_boxes.astype(xp.float32),
        lap_complete=lap,
        stuck=is_stuck,
        departed=departed,
        truncated=truncated & ~(is_stuck | departed | lap | stalled),
        stalled=stalled & ~(is_stuck | departed | lap),
        outside=outside,
        in_intersection=in_inter & normal_path,
        failure_box=xp.mod(new_rs["next_idx"] - 1, n_boxes),
    )
    return new_rs, reward.astype(xp.float32), done, info

"""`LaneSim`: one EyeBot on a track in numpy, stepped by wall-clock-free sim time.

It is the world behind the simulated `eye` HAL: the runner's `VWSetSpeed` holds a command,
`OSWait(ms)` advances sim time, `CAMGetGray` renders. Every control period (100 ms) it applies
the same latency queue, kinematics and seed rules as the JAX training env, from the same code.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import rules
from .camera import CameraSpec
from .kinematics import integrate, wheel_speeds
from .world import CONTROL_PERIOD_MS, STEERING_LIMIT_DEG, DomainRandomization, LaneWorld, episode_params, motor_model


class LaneSim:
    def __init__(self, world: LaneWorld, seed: int = 0, randomization: DomainRandomization | None = None,
                 max_steps: int = rules.EVAL_MAX_STEPS, steer_limit_deg: float = STEERING_LIMIT_DEG, obstacles=()):
        self.world = world
        self.rng = np.random.default_rng(seed)
        self.randomization = randomization or DomainRandomization()
        self.max_steps = max_steps
        self.steer_limit_deg = steer_limit_deg
        self.obstacles = list(obstacles)  # (x_mm, y_mm, radius_mm), seen by the front PSD
        self.consts = world.camera.constants(np)
        self.spawns = [tuple(s) for s in world.spawns]
        self.reset(0)

    @classmethod
    def from_track_file(cls, path: str | Path, seed: int = 0, **kwargs) -> "LaneSim":
        return cls(LaneWorld.from_track(path, CameraSpec()), seed=seed, **kwargs)

    def reset(self, spawn_index: int) -> None:
        x, y, phi, box_id, lane = self.world.spawns[spawn_index % len(self.world.spawns)]
        self.lane = int(lane)
        self.geometry = self.world.geometry.select(np, self.lane)
        self.x, self.y, self.yaw = float(x), float(y), math.radians(phi)
        u = self.rng.uniform(size=DomainRandomization.NUM_DRAWS)
        self.params = episode_params(np, u, self.randomization, self.world.camera.spec)
        self.rule_state = rules.rule_state(np, int(box_id), self.x, self.y, self.geometry.num_boxes)
        self.queue = [(0.0, 0.0)] * (int(self.params["latency"]) + 1)
        self.command = (0.0, 0.0)
        self.clock_ms = 0.0
        self._pending_ms = 0.0
        self.frames = 0
        self.episode_done = False
        self.last_info: dict = {}
        self.trajectory = [(self.x, self.y)]

    # --- the HAL side
    def set_speed(self, lin_mm_s: float, ang_deg_s: float) -> None:
        self.command = (float(lin_mm_s), float(ang_deg_s))

    def advance(self, ms: float) -> None:
        """Advance sim time; each full control period applies one control step."""
        self.clock_ms += ms
        self._pending_ms += ms
        while self._pending_ms >= CONTROL_PERIOD_MS - 1e-9:
            self._pending_ms -= CONTROL_PERIOD_MS
            self._control_step()

    def gray_frame(self) -> np.ndarray:
        self.frames += 1
        obs = self.world.observe(np, self.consts, np.array([self.x]), np.array([self.y]), np.array([self.yaw]),
                                 {k: np.asarray(v)[None] for k, v in self.params.items()}, np.array([self.frames], np.uint32))
        return np.round(obs[0, 0] * 255.0).astype(np.uint8)

    def psd_front_mm(self) -> int:
        best = 9999.0
        cx, cy = math.cos(self.yaw), math.sin(self.yaw)
        for ox, oy, radius in self.obstacles:
            along = (ox - self.x) * cx + (oy - self.y) * cy
            across = abs(-(ox - self.x) * cy + (oy - self.y) * cx)
            if along > 0 and across < radius:
                best = min(best, along - math.sqrt(radius**2 - across**2))
        return int(best)

    @property
    def progress(self) -> float:
        return float(self.rule_state["n_visited"]) / float(self.geometry.num_boxes)

    # --- one control period
    def _control_step(self) -> None:
        if self.episode_done:
            return
        self.queue = [self.command] + self.queue[:-1]
        lin, ang = self.queue[-1]
        left, right = wheel_speeds(np, lin, ang, motor_model(self.params))
        x, y, yaw = integrate(np, self.x, self.y, self.yaw, float(left), float(right), CONTROL_PERIOD_MS / 1000.0)
        self.x, self.y, self.yaw = float(x), float(y), float(yaw)
        self.trajectory.append((self.x, self.y))
        self.rule_state, reward, done, info = rules.step(
            np, self.rule_state, self.geometry, np.float32(self.x), np.float32(self.y), np.float32(math.degrees(self.yaw)),
            np.float32(ang), np.float32(self.steer_limit_deg), self.max_steps)
        self.last_info = {k: np.asarray(v).item() for k, v in info.items()} | {"reward": float(reward)}
        self.episode_done = bool(done)

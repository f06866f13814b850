"""The MJX arm behind the Pi client's HAL, so the whole seed-001 loop runs closed-loop in sim.

    mjxlab-arm-client --server 127.0.0.1:5555 --hal sim \\
        --sim-factory mjxlab.tasks.arm.sim_hal:make --sim-option height=48 --sim-option width=64

`MJXArmHAL` implements `mjxlab_deploy.arm.hal.SimArmHAL` (the deploy package cannot import
JAX, so the sim lives on this side and is plugged in through `--sim-factory`): `set_joints`
clamps and stores the servo command, `step(dt)` runs the physics for `dt` with that command
held (SG90 servo law, sag, deadband), `capture_jpeg` renders the scene camera and JPEG-encodes
it, and `joint_state` reports the last command, as the real arm without encoders does
(`true_joint_deg` is what an encoder would read, for tests and diagnostics).

Two jitted programs (observe, and advance by a fixed number of physics substeps), compiled on
first use: the settle at reset uses the substeps of one period at `rate_hz`, which is what the
client then asks for every frame, so a run compiles each once.
"""

from __future__ import annotations

import dataclasses
import io
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab_deploy.arm.hal import clamp_joints, limits_array

from .arm import HOME_DEG, LIMITS_DEG
from .env import ArmEnv, ArmEnvConfig, CameraConfig, Randomization


class MJXArmHAL:
    """One simulated arm (no batch axis). Every accepted command is kept in `commands`."""

    def __init__(self, env_cfg: ArmEnvConfig = ArmEnvConfig(), rate_hz: float = 5.0, seed: int = 0,
                 placement: Sequence[float] | None = None, jpeg_quality: int = 85) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if not 1 <= jpeg_quality <= 95:
            raise ValueError(f"jpeg_quality must be in 1..95 (pillow's useful range), got {jpeg_quality}")
        self.env = ArmEnv(env_cfg)
        self.rate_hz = float(rate_hz)
        self.jpeg_quality = int(jpeg_quality)
        self.limits = limits_array(LIMITS_DEG)
        self.commands: list[np.ndarray] = []
        self._observe = jax.jit(self.env.observe)
        self._advance = jax.jit(self.env.advance, static_argnums=2)
        self._raw_initial = jax.jit(self.env.raw_initial)
        self.reset(seed, placement)

    def substeps_for(self, dt: float) -> int:
        """Physics steps that make up `dt` seconds (at least one)."""
        if not dt > 0:
            raise ValueError(f"step(dt) needs dt > 0 seconds, got {dt}")
        return max(1, int(round(dt * self.env.cfg.physics_hz)))

    def reset(self, seed: int = 0, placement: Sequence[float] | None = None) -> None:
        """A fresh episode (domain randomisation drawn from `seed`), settled at home for one period."""
        xy = None if placement is None else jnp.asarray(placement, jnp.float32)
        if xy is not None and xy.shape != (2,):
            raise ValueError(f"placement must be the tissue's (x, y) in metres, got {list(np.shape(placement))} values")
        self._command = clamp_joints(HOME_DEG, self.limits)
        state = self._raw_initial(jax.random.PRNGKey(seed), xy)
        self._state = self._advance(state, jnp.asarray(self._command, jnp.float32), self.substeps_for(1.0 / self.rate_hz))
        self.sim_time = 1.0 / self.rate_hz

    # --- SimArmHAL ------------------------------------------------------------------------

    def set_joints(self, deg: Sequence[float]) -> None:
        self._command = clamp_joints(deg, self.limits)
        self.commands.append(self._command.copy())

    def joint_state(self) -> np.ndarray:
        return self._command.copy()

    def step(self, dt: float) -> None:
        # blocking, so that the physics is charged to `step` rather than to the next capture
        self._state = jax.block_until_ready(self._advance(self._state, jnp.asarray(self._command, jnp.float32), self.substeps_for(dt)))
        self.sim_time += dt

    def capture_rgb(self) -> np.ndarray:
        """The scene camera as uint8 RGB [H, W, 3] (camera noise included)."""
        return np.asarray(self._observe(self._state)["image"])

    def capture_jpeg(self) -> bytes:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(self.capture_rgb()).save(buf, format="JPEG", quality=self.jpeg_quality)
        return buf.getvalue()

    def close(self) -> None:
        pass

    # --- what only a simulator knows -----------------------------------------------------

    def sim_command_deg(self) -> np.ndarray:
        """The servo target the physics is holding (the env's `command`)."""
        return np.asarray(self._state.info["command"], np.float64)

    def true_joint_deg(self) -> np.ndarray:
        """The joint angles an encoder would read (servo degrees, without horn offsets)."""
        return np.asarray(self.env.joint_deg(self._state), np.float64)

    def metrics(self) -> dict[str, float]:
        return {k: float(v) for k, v in self._state.metrics.items()}


def make(height: int = 480, width: int = 640, rate_hz: float = 5.0, seed: int = 0, placement: Sequence[float] | None = None,
         jpeg_quality: int = 85, randomize: bool = True, noise_std: float = 0.02, physics_hz: float = 120.0) -> MJXArmHAL:
    """The `--sim-factory` entry: the task's arm scene with its camera at `height` x `width`
    (the seed's 480x640 by default; the server resizes to the model's size anyway).
    Every argument may come from `--sim-option KEY=VALUE`."""
    integers = dict(height=height, width=width, seed=seed, jpeg_quality=jpeg_quality)
    for key, value in integers.items():
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"sim option {key} must be an integer, got {value!r}")
    if height < 8 or width < 8:
        raise ValueError(f"sim camera must be at least 8x8 pixels, got {height}x{width}")
    cfg = ArmEnvConfig(
        physics_hz=float(physics_hz),
        camera=dataclasses.replace(CameraConfig(), height=height, width=width, noise_std=float(noise_std)),
        randomization=dataclasses.replace(Randomization(), enabled=bool(randomize)),
    )
    return MJXArmHAL(cfg, rate_hz=float(rate_hz), seed=seed, placement=placement, jpeg_quality=jpeg_quality)

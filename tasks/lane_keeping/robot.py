"""The EyeBot-8-class robot: an MJX differential drive, and a kinematic twin for quick CPU runs.

Both backends take the same wheel ground speeds (mm/s, from `kinematics.wheel_speeds`, which
applies the motor model) and report the pose in mm and radians, so the env does not care which
one runs. The MJX model: a 0.75 kg chassis on two 30 mm wheels 90 mm apart (velocity-servoed
hinge joints) and two frictionless casters, on a floor whose friction is randomised. Two details
keep it on its commands: the casters' contacts take their condim 1 by priority (MuJoCo otherwise
combines by max, and the casters scrubbed at the floor's friction: full lock turned 8.7 deg/s for
90), and each wheel joint has a geared motor's reflected inertia (armature 1e-3 kg m^2; the bare
30 g wheel against its servo at 5 ms steps made the yaw ring).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from mjxlab_deploy.lanesim.kinematics import WHEEL_BASE_MM, integrate

WHEEL_RADIUS_M = 0.03
BACKENDS = ("mjx", "kinematic")  # env.backend

EYEBOT_XML = f"""
<mujoco model="eyebot8">
  <option timestep="0.005" integrator="implicitfast"/>
  <default>
    <geom contype="1" conaffinity="0" friction="0.05 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" contype="0" conaffinity="1" friction="1.0 0.005 0.0001"/>
    <body name="chassis" pos="0 0 {WHEEL_RADIUS_M}">
      <freejoint name="root"/>
      <geom name="body" type="box" size="0.09 0.07 0.03" pos="-0.02 0 0.035" mass="0.75" contype="0"/>
      <geom name="caster_rear" type="sphere" size="0.01" pos="-0.085 0 -0.0196" mass="0.01" condim="1" priority="1"/>
      <geom name="caster_front" type="sphere" size="0.01" pos="0.065 0 -0.0196" mass="0.01" condim="1" priority="1"/>
      <body name="wheel_left" pos="0 {WHEEL_BASE_MM / 2000} 0">
        <joint name="left" type="hinge" axis="0 1 0" damping="0.0005" armature="0.001"/>
        <geom name="wheel_left" type="sphere" size="{WHEEL_RADIUS_M}" mass="0.03"/>
      </body>
      <body name="wheel_right" pos="0 {-WHEEL_BASE_MM / 2000} 0">
        <joint name="right" type="hinge" axis="0 1 0" damping="0.0005" armature="0.001"/>
        <geom name="wheel_right" type="sphere" size="{WHEEL_RADIUS_M}" mass="0.03"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <velocity name="left" joint="left" kv="0.5" ctrlrange="-30 30"/>
    <velocity name="right" joint="right" kv="0.5" ctrlrange="-30 30"/>
  </actuator>
</mujoco>
"""


@dataclass(frozen=True)
class KinematicRobot:
    """Exact unicycle arcs: the quick-preset backend (no contact, no slip)."""

    control_dt: float = 0.1

    def init(self, x_mm, y_mm, yaw, friction) -> Any:
        del friction
        return dict(x=jnp.asarray(x_mm, jnp.float32), y=jnp.asarray(y_mm, jnp.float32), yaw=jnp.asarray(yaw, jnp.float32))

    def step(self, ps, left_mm_s, right_mm_s, friction) -> Any:
        del friction
        x, y, yaw = integrate(jnp, ps["x"], ps["y"], ps["yaw"], left_mm_s, right_mm_s, self.control_dt)
        return dict(x=x, y=y, yaw=yaw)

    def pose(self, ps):
        return ps["x"], ps["y"], ps["yaw"]


class MJXRobot:
    """MuJoCo XLA physics: wheel servos, contacts and friction, `substeps` per control period."""

    def __init__(self, control_dt: float = 0.1, timestep: float = 0.005, iterations: int = 100, ls_iterations: int = 50):
        if iterations < 1 or ls_iterations < 1:
            raise ValueError(f"env.solver_iterations ({iterations}) and env.solver_ls_iterations ({ls_iterations}) must be >= 1")
        spec = mujoco.MjModel.from_xml_string(EYEBOT_XML)
        spec.opt.timestep = timestep
        spec.opt.iterations, spec.opt.ls_iterations = iterations, ls_iterations
        self.mj_model = spec
        self.model = mjx.put_model(spec)
        self.substeps = max(1, int(round(control_dt / timestep)))
        self.floor = mujoco.mj_name2id(spec, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._data0 = mjx.make_data(self.model)

    def _model(self, friction):
        return self.model.replace(geom_friction=self.model.geom_friction.at[self.floor, 0].set(friction))

    def init(self, x_mm, y_mm, yaw, friction) -> mjx.Data:
        qpos = self._data0.qpos
        qpos = qpos.at[0:3].set(jnp.array([x_mm / 1000.0, y_mm / 1000.0, WHEEL_RADIUS_M]))
        qpos = qpos.at[3:7].set(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
        data = self._data0.replace(qpos=qpos)
        return mjx.forward(self._model(friction), data)

    def step(self, data: mjx.Data, left_mm_s, right_mm_s, friction) -> mjx.Data:
        model = self._model(friction)
        ctrl = jnp.stack([left_mm_s, right_mm_s]) / (1000.0 * WHEEL_RADIUS_M)  # wheel rad/s
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(model, d), data)

    def pose(self, data: mjx.Data):
        q = data.qpos[3:7]
        yaw = jnp.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        return data.qpos[0] * 1000.0, data.qpos[1] * 1000.0, yaw


def make_robot(backend: str, control_dt: float = 0.1, iterations: int = 100, ls_iterations: int = 50):
    if backend == "kinematic":
        return KinematicRobot(control_dt)
    if backend == "mjx":
        return MJXRobot(control_dt, iterations=iterations, ls_iterations=ls_iterations)
    raise ValueError(f"env.backend must be {' or '.join(map(repr, BACKENDS))}, got {backend!r}")

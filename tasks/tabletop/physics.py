"""Small MJX probe worlds: a pushed cube (experiments A, B, push_benchmark) and a two-finger grasp
(experiment C), plus the closed-form predictions they are checked against.

Each world is one MJX model whose per-simulation parameters (mass, inertia, friction, force)
are batched with `jax.vmap`, so a whole likelihood table or force sweep is one jitted call.
The table's own friction is zero: MuJoCo combines geom frictions with `max`, so the contact
friction is exactly the object's coefficient.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from mjxlab.errors import ConfigError

G = 9.81


def check_solver_caps(owner: str, iterations: int, ls_iterations: int) -> None:
    """MuJoCo's constraint solver needs at least one iteration and one line-search step."""
    for name, value in (("solver_iterations", iterations), ("solver_ls_iterations", ls_iterations)):
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{owner}.{name} = {value!r}: must be an integer >= 1 (MuJoCo's defaults: "
                              "solver_iterations=100, solver_ls_iterations=50)")


# ----------------------------------------------------------------------------- push world

@dataclasses.dataclass(frozen=True)
class PushConfig:
    side: float = 0.05  # cube edge (m)
    timestep: float = 0.002
    push_time: float = 0.02  # constant horizontal force at the centre of mass for this long (s)
    horizon: float = 1.0  # simulated time; long enough for every push to come to rest
    n_traj: int = 26  # trajectory samples returned (for plots), evenly spaced in time
    chunk: int = 0  # >0: evaluate in fixed-size chunks (one compilation for any batch size)
    # MJX constraint solver caps (MuJoCo's opt.iterations / opt.ls_iterations; defaults unchanged).
    # Why: on a GPU the solver's while loops dominate each step (latency-bound); a sliding cube
    # converges in a few iterations (benchmarks/tabletop/solver_caps.py measures the deviation)
    solver_iterations: int = 100
    solver_ls_iterations: int = 50

    def __post_init__(self) -> None:
        check_solver_caps("PushConfig", self.solver_iterations, self.solver_ls_iterations)


def _push_xml(cfg: PushConfig) -> str:
    h = cfg.side / 2
    return f"""<mujoco model="push">
  <option timestep="{cfg.timestep}" cone="pyramidal" iterations="{cfg.solver_iterations}" ls_iterations="{cfg.solver_ls_iterations}"/>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" friction="0 0 0"/>
    <body name="cube" pos="0 0 {h}"><freejoint/>
      <geom name="cube" type="box" size="{h} {h} {h}" mass="1" friction="0.5 0.005 0.0001"/></body>
  </worldbody></mujoco>"""


@functools.lru_cache(maxsize=8)
def push_model(cfg: PushConfig) -> mjx.Model:
    return mjx.put_model(mujoco.MjModel.from_xml_string(_push_xml(cfg)))


def make_push_sim(cfg: PushConfig):
    """(mass, mu, force, push_time) -> (final x displacement, x trajectory [n_traj]) for one push.
    push_time is an input, not a constant, so experiments with different pushes share a compile."""
    mx = push_model(dataclasses.replace(cfg, push_time=0.0))
    n_steps = int(round(cfg.horizon / cfg.timestep))
    every = max(n_steps // (cfg.n_traj - 1), 1)
    I = cfg.side**2 / 6

    def sim(mass, mu, force, push_time):
        n_push = jnp.round(push_time / cfg.timestep)
        m = mx.replace(body_mass=mx.body_mass.at[1].set(mass),
                       body_inertia=mx.body_inertia.at[1].set(mass * I),
                       geom_friction=mx.geom_friction.at[1, 0].set(mu))
        d = mjx.make_data(m)

        def step(d, i):
            xf = jnp.zeros((2, 6)).at[1, 0].set(jnp.where(i < n_push, force, 0.0))
            d = mjx.step(m, d.replace(xfrc_applied=xf))
            return d, d.qpos[0]

        d, xs = jax.lax.scan(step, d, jnp.arange(n_steps))
        traj = jnp.concatenate([jnp.zeros(1), xs[every - 1::every]])[: cfg.n_traj]
        return d.qpos[0], traj

    return sim


@functools.lru_cache(maxsize=8)
def _batched_push_cached(cfg: PushConfig):
    return jax.jit(jax.vmap(make_push_sim(cfg)))


# XLA:CPU (jaxlib 0.10.2, 2-core machine) never finishes one execution of 4,000 pushes: its threads
# all sit idle waiting for work (2,048 pushes take 19 s). On the CPU a batch runs in chunks of this many.
CPU_MAX_PUSHES_PER_EXECUTION = 1024


def execution_chunk(chunk: int, n: int, backend: str) -> int:
    """The chunk `push_batch` runs `n` pushes in: `chunk` if set, else one execution, except on
    the CPU where a batch above CPU_MAX_PUSHES_PER_EXECUTION is split (the same numbers)."""
    if chunk > 0:
        return chunk
    return CPU_MAX_PUSHES_PER_EXECUTION if backend == "cpu" and n > CPU_MAX_PUSHES_PER_EXECUTION else 0


def push_batch(cfg: PushConfig, mass, mu, force):
    """Displacements of many pushes (broadcast inputs). With cfg.chunk, pads to fixed chunks so
    every caller shares one compilation (why: MJX compiles take tens of seconds on CPU)."""
    mass, mu, force = jnp.broadcast_arrays(*(jnp.asarray(x, jnp.float32) for x in (mass, mu, force)))
    shape = mass.shape
    flat = [x.reshape(-1) for x in (mass, mu, force)]
    fn = _batched_push_cached(dataclasses.replace(cfg, push_time=0.0))
    flat.append(jnp.full_like(flat[0], cfg.push_time))
    n = flat[0].shape[0]
    chunk = execution_chunk(cfg.chunk, n, jax.default_backend())
    disp, traj = fn(*flat) if chunk <= 0 else run_in_chunks(fn, flat, chunk)
    return disp.reshape(shape), traj.reshape(shape + (cfg.n_traj,))


def run_in_chunks(fn, columns, chunk: int) -> tuple:
    """`fn` over equal-length 1-D columns, `chunk` rows a call: the last chunk is padded with each
    column's first value, so every call has one shape (one compilation); each of `fn`'s outputs is
    concatenated and cut back to the columns' length."""
    n = columns[0].shape[0]
    pad = (-n) % chunk
    padded = [jnp.concatenate([x, jnp.full((pad,), x[0], x.dtype)]) for x in columns]
    outs = [fn(*(x[i:i + chunk] for x in padded)) for i in range(0, n + pad, chunk)]
    return tuple(jnp.concatenate([o[k] for o in outs])[:n] for k in range(len(outs[0])))


def coulomb_displacement(mass, mu, force, push_time, g: float = G):
    """Final slide of a block pushed for `push_time`: no motion below the static threshold
    mu m g; otherwise accelerate at (f - mu m g)/m, then decelerate at mu g until rest."""
    a = jnp.maximum(force / mass - mu * g, 0.0)
    v = a * push_time
    return 0.5 * a * push_time**2 + v**2 / (2 * mu * g)


def coulomb_trajectory(mass, mu, force, push_time, t, g: float = G):
    a = jnp.maximum(force / mass - mu * g, 0.0)
    v = a * push_time
    x_push = 0.5 * a * jnp.minimum(t, push_time) ** 2
    s = jnp.clip(t - push_time, 0.0, v / (mu * g))
    return x_push + v * s - 0.5 * mu * g * s**2


def frictionless_displacement(mass, force, push_time):
    """The seed's dreamed displacement f dt^2 / (2 m) (no friction, push phase only)."""
    return force * push_time**2 / (2 * mass)


# ----------------------------------------------------------------------------- grasp world

@dataclasses.dataclass(frozen=True)
class GraspConfig:
    timestep: float = 0.002
    close_time: float = 0.25  # fingers squeeze with the grip force before lifting (s)
    lift_time: float = 0.8  # cosine ramp: peak acceleration (pi^2/2) H / T^2 ~ 3% of g
    hold_time: float = 0.25
    lift_height: float = 0.04
    finger_gap: float = 0.001  # initial clearance per side (m)
    finger_damping: float = 100.0  # N s/m: slow, gentle closing at every grip force
    lift_kp: float = 20000.0
    lifted_fraction: float = 0.5  # lifted = object rose at least this fraction of the lift
    cone: str = "elliptic"  # pyramidal cones creep under sustained shear in MuJoCo's soft contacts
    impratio: float = 10.0  # stiffer friction than normal: static friction holds without creep


def _grasp_xml(cfg: GraspConfig) -> str:
    # collision bits: fingers touch only the object, the object touches fingers and table; no
    # zero-friction pair exists (an elliptic cone with mu = 0 is singular in MJX)
    return f"""<mujoco model="grasp">
  <option timestep="{cfg.timestep}" cone="{cfg.cone}" impratio="{cfg.impratio}"/>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" friction="0 0 0" contype="4" conaffinity="1"/>
    <body name="obj" pos="0 0 0.025"><freejoint/>
      <geom name="obj" type="box" size="0.025 0.025 0.025" mass="0.1" contype="3" conaffinity="3" friction="0.5 0.005 0.0001"/></body>
    <body name="carrier" pos="0 0 0.025">
      <joint name="lift" type="slide" axis="0 0 1" damping="400"/>
      <geom type="box" size="0.01 0.01 0.01" mass="0.3" contype="0" conaffinity="0"/>
      <body name="left" pos="-0.05 0 0"><joint name="lx" type="slide" axis="1 0 0" damping="{cfg.finger_damping}"/>
        <geom name="left" type="box" size="0.005 0.02 0.018" mass="0.05" contype="2" conaffinity="1" friction="0 0 0"/></body>
      <body name="right" pos="0.05 0 0"><joint name="rx" type="slide" axis="-1 0 0" damping="{cfg.finger_damping}"/>
        <geom name="right" type="box" size="0.005 0.02 0.018" mass="0.05" contype="2" conaffinity="1" friction="0 0 0"/></body>
    </body>
  </worldbody>
  <actuator>
    <position name="lift" joint="lift" kp="{cfg.lift_kp}" ctrllimited="false"/>
    <motor name="lx" joint="lx" ctrllimited="false"/><motor name="rx" joint="rx" ctrllimited="false"/>
  </actuator></mujoco>"""


@functools.lru_cache(maxsize=8)
def grasp_model(cfg: GraspConfig) -> tuple[mujoco.MjModel, mjx.Model]:
    m = mujoco.MjModel.from_xml_string(_grasp_xml(cfg))
    return m, mjx.put_model(m)


def make_grasp_sim(cfg: GraspConfig):
    """(half_side, mass, mu, grip_force) -> (object rise (m), mean finger normal force in the hold
    phase (N)). The cube sits on the table; fingers start `finger_gap` from its faces."""
    m0, mx = grasp_model(cfg)
    obj_g, left_g, right_g = (mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("obj", "left", "right"))
    body_obj = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_BODY, "obj")
    n_close = int(round(cfg.close_time / cfg.timestep))
    n_lift = int(round(cfg.lift_time / cfg.timestep))
    n_hold = int(round(cfg.hold_time / cfg.timestep))
    n_steps = n_close + n_lift + n_hold
    qadr_obj = m0.jnt_qposadr[m0.body_jntadr[body_obj]]
    qadr = {n: m0.jnt_qposadr[mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ("lift", "lx", "rx")}

    def sim(half, mass, mu, grip):
        size = mx.geom_size.at[obj_g].set(jnp.stack([half, half, half]))
        fr = mx.geom_friction.at[obj_g, 0].set(mu)
        m = mx.replace(geom_size=size, geom_rbound=mx.geom_rbound.at[obj_g].set(jnp.sqrt(3.0) * half),
                       geom_friction=fr, body_mass=mx.body_mass.at[body_obj].set(mass),
                       body_inertia=mx.body_inertia.at[body_obj].set(mass * (2 * half) ** 2 / 6 * jnp.ones(3)))
        d = mjx.make_data(m)
        # cube on the table; carrier at the cube's centre height; fingers `finger_gap` off its faces
        open_ = 0.05 - (half + 0.005 + cfg.finger_gap)
        qpos = d.qpos.at[qadr_obj + 2].set(half).at[qadr["lift"]].set(half - 0.025)
        qpos = qpos.at[qadr["lx"]].set(open_).at[qadr["rx"]].set(open_)
        d = d.replace(qpos=qpos)
        z0 = half - 0.025

        def step(d, i):
            s = jnp.clip((i - n_close) / n_lift, 0.0, 1.0)
            target = z0 + cfg.lift_height * 0.5 * (1 - jnp.cos(jnp.pi * s))
            d = d.replace(ctrl=jnp.stack([target, grip, grip]))
            d = mjx.step(m, d)
            c = d._impl.contact
            fn = d._impl.efc_force[jnp.maximum(c.efc_address, 0)] * (c.efc_address >= 0)
            touch = (c.dist < 1e-3)
            left = jnp.sum(jnp.where(touch & jnp.any(c.geom == left_g, -1) & jnp.any(c.geom == obj_g, -1), fn, 0.0))
            right = jnp.sum(jnp.where(touch & jnp.any(c.geom == right_g, -1) & jnp.any(c.geom == obj_g, -1), fn, 0.0))
            return d, jnp.maximum(left, right)

        d, forces = jax.lax.scan(step, d, jnp.arange(n_steps))
        rise = d.qpos[qadr_obj + 2] - half
        return rise, jnp.mean(forces[n_close + n_lift:])

    return sim


def grasp_band(mass, mu, crush_force, g: float = G):
    """Closed form: F_min = m g / (2 mu) (two frictional faces), F_max = F_crush."""
    return mass * g / (2 * mu), crush_force


def classify(grip, f_min, f_max):
    """0 = drops, 1 = lifts safely, 2 = crushes (crush wins: the damage happens on contact)."""
    return jnp.where(grip >= f_max, 2, jnp.where(grip >= f_min, 1, 0))

"""Lane keeping from pixels: a brax `Env` over MJX (or kinematic) physics and a JAX camera.

Observation: the EyeBot camera, float32 [1, 120, 160] in [0, 1] (8-bit levels). Action: tanh(u)
in [-1, 1]; the executed RoBIOS command is `VWSetSpeed(150, int(limit * tanh u))`. The limit
(deg/s) is the env's curriculum: it ramps 45 -> 90 over the first 10% of training (the seed's
500 "episodes") from the trainer's progress in `state.info["train_progress"]`
(`mjxlab.envs.TRAIN_PROGRESS`), which is 1.0 (the final limit) unless a trainer writes it, so
evaluation and export drive at `steer_limit_end_deg`. The limit also scales the reward's steering
cost. Reward, progress and termination are the seed's (`lanesim.rules`).

Courses: `env.track` (one file) or `env.tracks` (a distribution, `courses.py`). With several,
each env draws its course uniformly at every reset (`info["course"]`); their textures, boxes and
spawn catalogues are stacked on the device (`lanesim.world.CourseStack`), so one program drives
them all. One course takes the single-track path (no draw, its own texture constants), so
`env.track` runs are what they were.

The env splits `step` into `advance` (physics + rules) and `observe` (render), so
`mjxlab.envs.AutoReset` can respawn finished robots before rendering: one render per step.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mjxlab.envs import TRAIN_PROGRESS, PixelEnv
from mjxlab.errors import ConfigError
from mjxlab.rl.ppo import linear_schedule
from mjxlab_deploy.lanesim import rules
from mjxlab_deploy.lanesim.camera import CameraSpec
from mjxlab_deploy.lanesim.kinematics import wheel_speeds
from mjxlab_deploy.lanesim.world import CourseStack, DomainRandomization, episode_params, motor_model, steer_command

from .courses import CourseSpec, TrackSet, build_worlds, course_specs, resolve_track
from .robot import make_robot

COURSE_STREAM = 0x636F  # fold_in tag of the reset key's course draw (several courses only: one course draws nothing)
TRUNCATION_KINDS = ("step_cap", "lap")
REWIND_STREAM = 0x7277  # fold_in tag of the reset key's rewind draw (env.rewind_boxes > 0 only)


@dataclass(frozen=True)
class LaneEnvConfig:
    track: str = "default"  # a track file, or the name of one shipped in tasks/lane_keeping/tracks/
    tracks: TrackSet = field(default_factory=TrackSet)  # a distribution of courses (courses.py); empty: `track` alone
    backend: str = "mjx"  # mjx | kinematic
    # MJX constraint solver caps per physics step (MuJoCo's defaults). A batched solve runs until its
    # slowest env converges, so on a GPU these caps bound the cost of each of the 20 substeps.
    solver_iterations: int = 100
    solver_ls_iterations: int = 50
    forward_speed_mm_s: float = 150.0
    control_period_ms: float = 100.0
    max_steps: int = rules.TRAIN_MAX_STEPS
    quantize_command: bool = True  # RoBIOS takes integer deg/s
    texel_mm: float = 5.0
    spawn_jitter_mm: float = 0.0
    spawn_jitter_deg: float = 0.0
    # The steering-limit curriculum on training progress p in [0, 1]. The seed ramps over 500
    # "episodes" of a counter that advances once per PPO update (<= 512 steps): about 10% of its
    # ~5000-update runs.
    steer_limit_start_deg: float = 45.0
    steer_limit_end_deg: float = 90.0
    steer_limit_ramp_end: float = 0.10
    # End an episode after this many control steps without reaching the next progress box (0: never,
    # the seed's rules; `lanesim.rules` says why one would). Leave room for the longest gap between
    # boxes, the crossing.
    stall_limit_steps: int = 0
    # The seed's sparse bonuses (+100 every 20th box counted from the spawn, +1000 for a lap): the
    # camera cannot tell when they come, so with few envs they dominate the advantages.
    milestone_reward: float = rules.MILESTONE_REWARD
    lap_reward: float = rules.LAP_REWARD
    # Rewind on failure (the seed's own proposal, not its rules): when a training episode ends by
    # departure, stuck or stall, the next one starts, with probability `rewind_prob`, from the pose
    # the robot had on entering the box `rewind_boxes` before the one it failed in, so a hard spot
    # (the crossing) is tried again at once instead of after most of a lap. 0: off (the seed's).
    # Training only: evaluation starts every episode from the spawn catalogue.
    rewind_boxes: int = 0
    rewind_prob: float = 0.5
    # Which episode ends are time limits for the value estimate (`info["truncation"]`: PPO bootstraps
    # through them instead of treating them as terminal states): "step_cap" and/or "lap". The seed
    # treats every end as terminal, so the value must foresee a lap's end, which the camera cannot
    # see (it depends on where the episode was spawned). () = the seed's. Training only.
    truncate_at: tuple[str, ...] = ()
    camera: CameraSpec = field(default_factory=CameraSpec)
    randomization: DomainRandomization = field(default_factory=DomainRandomization)


class LaneKeepingEnv(PixelEnv):
    """The lane env on the config's course(s), or on `courses` (evaluation's held-out set).

    `max_steps`: the episode cap (default `cfg.max_steps`), or one cap per course (evaluation:
    `courses.lap_step_cap`)."""

    def __init__(self, cfg: LaneEnvConfig, max_steps: int | tuple[int, ...] | None = None,
                 courses: tuple[CourseSpec, ...] | None = None):
        unknown = set(cfg.truncate_at) - set(TRUNCATION_KINDS)
        if unknown:
            raise ConfigError(f"env.truncate_at = {list(cfg.truncate_at)}: unknown {sorted(unknown)}; "
                              f"valid: {', '.join(TRUNCATION_KINDS)} (empty: every end is terminal, the seed's)")
        self.cfg = cfg
        self.course_specs = courses or course_specs(cfg.track, cfg.tracks)
        self.courses = build_worlds(self.course_specs, cfg.camera, cfg.texel_mm)
        self.world = self.courses[0]  # the course of a one-course env (LaneSim, export, video)
        self.num_courses = len(self.courses)
        self.stack = CourseStack.from_worlds(self.courses)
        caps = max_steps or cfg.max_steps
        self.step_caps = tuple(caps) if isinstance(caps, tuple) else (int(caps),) * self.num_courses
        if len(self.step_caps) != self.num_courses:
            raise ValueError(f"max_steps gives {len(self.step_caps)} caps for {self.num_courses} courses")
        self.max_steps = max(self.step_caps)
        self.robot = make_robot(cfg.backend, cfg.control_period_ms / 1000.0, cfg.solver_iterations, cfg.solver_ls_iterations)
        self.consts = self.world.camera.constants(jnp) if self.num_courses == 1 else self.stack.constants(jnp)
        geo = self.stack.geometry  # one course: its lanes, as LaneWorld stacks them
        self.geometry = type(geo)(*(jnp.asarray(a) for a in (geo.corners, geo.centroids, geo.intersection, geo.num_boxes)))
        self.spawns = jnp.asarray(self.stack.spawns, jnp.float32)  # [C, S_max, 5]
        self.course_num_spawns = jnp.asarray(self.stack.num_spawns)
        self.num_spawns = len(self.world.spawns)  # of course 0
        self.queue_len = cfg.randomization.max_latency_steps + 1

    @property
    def observation_size(self):
        return (1, self.cfg.camera.height, self.cfg.camera.width)

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return self.cfg.backend

    # --- reset
    def initial(self, rng: jax.Array, spawn_index: jax.Array | None = None, course_index: jax.Array | None = None) -> State:
        """A fresh episode: on `course_index` (default: drawn uniformly, or course 0 when the spawn
        is given) from spawn `spawn_index` of that course's catalogue (default: drawn uniformly)."""
        if course_index is None:
            drawn = spawn_index is None and self.num_courses > 1
            course_index = jax.random.randint(jax.random.fold_in(rng, COURSE_STREAM), (), 0, self.num_courses) if drawn else 0
        course = jnp.asarray(course_index, jnp.int32)
        rng, spawn_rng, jitter_rng, dr_rng, noise_rng = jax.random.split(rng, 5)
        if spawn_index is None:
            count = self.num_spawns if self.num_courses == 1 else self.course_num_spawns[course]
            spawn_index = jax.random.randint(spawn_rng, (), 0, count)
        x, y, phi, box_id, lane = self.spawns[course, spawn_index]
        jitter = jax.random.uniform(jitter_rng, (3,), minval=-1.0, maxval=1.0)
        x = x + jitter[0] * self.cfg.spawn_jitter_mm
        y = y + jitter[1] * self.cfg.spawn_jitter_mm
        yaw = jnp.deg2rad(phi + jitter[2] * self.cfg.spawn_jitter_deg)
        return self._start(rng, dr_rng, noise_rng, course, lane.astype(jnp.int32), jnp.asarray(spawn_index, jnp.int32),
                           x, y, yaw, box_id.astype(jnp.int32))

    def initial_after(self, rng: jax.Array, finished: State) -> State:
        """The next training episode after `finished` ended: a fresh draw, or with
        `env.rewind_boxes` > 0 and a failure, a rewind to the entry of an earlier box."""
        fresh = self.initial(rng)
        k = self.cfg.rewind_boxes
        if k <= 0:
            return fresh
        m, info = finished.metrics, finished.info
        failed = (m["departed"] + m["stuck"] + m["stalled"]) > 0
        x, y, yaw, box = info["box_entries"][k]
        lucky = jax.random.uniform(jax.random.fold_in(rng, REWIND_STREAM)) < self.cfg.rewind_prob
        _, dr_rng, noise_rng = jax.random.split(jax.random.fold_in(rng, REWIND_STREAM + 1), 3)
        rewound = self._start(fresh.info["rng"], dr_rng, noise_rng, info["course"], info["lane"], info["spawn"],
                              x, y, yaw, box.astype(jnp.int32), rewound=True)
        pick = failed & lucky & (box >= 0)
        return jax.tree.map(lambda r, f: jnp.where(pick, r, f), rewound, fresh)

    def _start(self, rng, dr_rng, noise_rng, course, lane, spawn_index, x, y, yaw, box_id, rewound: bool = False) -> State:
        """An episode's first state: robot at (x mm, y mm, yaw rad) in box `box_id` of `lane`;
        `rewound` marks a rewind (`initial_after`)."""
        params = episode_params(jnp, jax.random.uniform(dr_rng, (DomainRandomization.NUM_DRAWS,)), self.cfg.randomization, self.cfg.camera)
        num_boxes = self.geometry.num_boxes[self.stack.geometry_row(course, lane)]
        info = dict(
            rules=rules.rule_state(jnp, box_id, x, y, num_boxes),
            course=course,
            lane=lane,
            spawn=spawn_index,
            params=params,
            queue=jnp.zeros((self.queue_len, 2)),
            **{TRAIN_PROGRESS: jnp.asarray(1.0, jnp.float32)},  # strong types: a weak leaf would recompile the update
            noise_seed=jax.random.bits(noise_rng, (), jnp.uint32),
            frame=jnp.zeros((), jnp.uint32),
            episode_return=jnp.zeros(()),
            failure_box=jnp.mod(box_id, num_boxes),
            in_intersection=jnp.zeros((), bool),
            outside=jnp.zeros((), bool),
            rng=rng,
        )
        metrics = dict(progress=(1.0 / num_boxes).astype(jnp.float32), lap_complete=jnp.zeros(()), stuck=jnp.zeros(()),
                       departed=jnp.zeros(()), stalled=jnp.zeros(()), episode_return=jnp.zeros(()), episode_length=jnp.zeros(()),
                       steer_limit_deg=jnp.asarray(self.cfg.steer_limit_end_deg, jnp.float32))
        if self.cfg.rewind_boxes > 0:
            # (x, y, yaw, box) on entering the current box, the one before, ...; box -1: none yet
            entries = jnp.full((self.cfg.rewind_boxes + 1, 4), -1.0).at[0].set(jnp.stack([x, y, yaw, jnp.mod(box_id, num_boxes)]))
            info.update(box_entries=entries, rewound=jnp.asarray(rewound))
            metrics["rewound"] = jnp.zeros(())
        if self.cfg.truncate_at:
            info["truncation"] = jnp.zeros(())
        pipeline_state = self.robot.init(x, y, yaw, params["friction"])
        obs = jnp.zeros(self.observation_size)
        return State(pipeline_state=pipeline_state, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()), metrics=metrics, info=info)

    # --- physics + rules
    def advance(self, state: State, action: jax.Array) -> State:
        info = state.info
        limit = self.steering_limit(info[TRAIN_PROGRESS])
        steer = steer_command(jnp, action[0], limit, self.cfg.quantize_command)
        command = jnp.stack([jnp.asarray(self.cfg.forward_speed_mm_s, jnp.float32), steer])
        queue = jnp.concatenate([command[None], info["queue"][:-1]], axis=0)
        lin, ang = queue[info["params"]["latency"]]
        left, right = wheel_speeds(jnp, lin, ang, motor_model(info["params"]))
        pipeline_state = self.robot.step(state.pipeline_state, left, right, info["params"]["friction"])
        x, y, yaw = self.robot.pose(pipeline_state)
        geo = self.geometry.select(jnp, self.stack.geometry_row(info["course"], info["lane"]))
        rs, reward, done, r_info = rules.step(jnp, info["rules"], geo, x, y, jnp.rad2deg(yaw), steer, limit, self.step_cap(info["course"]),
                                             self.cfg.stall_limit_steps, self.cfg.milestone_reward, self.cfg.lap_reward)
        episode_return = info["episode_return"] + reward
        metrics = dict(
            state.metrics,  # keep keys that wrappers (e.g. brax's) added
            progress=r_info["progress"],
            lap_complete=r_info["lap_complete"].astype(jnp.float32),
            stuck=r_info["stuck"].astype(jnp.float32),
            departed=r_info["departed"].astype(jnp.float32),
            stalled=r_info["stalled"].astype(jnp.float32),
            episode_return=episode_return,
            episode_length=rs["step"].astype(jnp.float32),
            steer_limit_deg=limit,
        )
        info = {**info, "rules": rs, "queue": queue, "episode_return": episode_return, "frame": info["frame"] + 1,
                "failure_box": r_info["failure_box"], "in_intersection": r_info["in_intersection"],
                "outside": r_info["outside"]}
        if self.cfg.rewind_boxes > 0:
            metrics["rewound"] = info["rewound"].astype(jnp.float32)  # train/rewound: the share of episodes that were rewinds
            entered = rs["n_visited"] > state.info["rules"]["n_visited"]
            entry = jnp.stack([x, y, yaw, r_info["failure_box"].astype(jnp.float32)])
            shifted = jnp.concatenate([entry[None], state.info["box_entries"][:-1]], axis=0)
            info["box_entries"] = jnp.where(entered, shifted, state.info["box_entries"])
        if self.cfg.truncate_at:
            cut = {"step_cap": r_info["truncated"], "lap": r_info["lap_complete"]}
            info["truncation"] = jnp.any(jnp.stack([cut[k] for k in self.cfg.truncate_at])).astype(jnp.float32)
        return state.replace(pipeline_state=pipeline_state, reward=reward, done=done.astype(jnp.float32), metrics=metrics, info=info)

    def step_cap(self, course: jax.Array):
        """The episode cap: an int when every course has the same, else course's own."""
        if len(set(self.step_caps)) == 1:
            return self.step_caps[0]
        return jnp.asarray(self.step_caps, jnp.int32)[course]

    def steering_limit(self, progress: jax.Array) -> jax.Array:
        """deg/s at training progress p (the curriculum; p = 1 after training)."""
        c = self.cfg
        return linear_schedule(c.steer_limit_start_deg, c.steer_limit_end_deg, c.steer_limit_ramp_end, progress)

    # --- camera
    def observe(self, state: State) -> jax.Array:
        x, y, yaw = self.robot.pose(state.pipeline_state)
        info = state.info
        seed = info["noise_seed"] ^ (info["frame"] * jnp.uint32(2654435761))
        params = jax.tree.map(lambda a: a[None], info["params"])
        if self.num_courses == 1:
            return self.world.observe(jnp, self.consts, x[None], y[None], yaw[None], params, seed[None])[0]
        return self.stack.observe(jnp, self.consts, info["course"][None], x[None], y[None], yaw[None], params, seed[None])[0]

    def reset_at(self, rng: jax.Array, spawn_index: jax.Array, course_index: jax.Array | int = 0) -> State:
        """Reset at a given spawn of course `course_index`'s catalogue (evaluation)."""
        state = self.initial(rng, spawn_index, course_index)
        return state.replace(obs=self.observe(state))

    def pose(self, state: State):
        """(x mm, y mm, yaw rad) of the robot."""
        return self.robot.pose(state.pipeline_state)


@functools.lru_cache(maxsize=8)
def make_env(cfg: LaneEnvConfig, max_steps: int | tuple[int, ...] | None = None,
             courses: tuple[CourseSpec, ...] | None = None) -> LaneKeepingEnv:
    """The env of a config, built once per process (rasterising the track's texture pyramid is
    the slow part; training, evaluation, restore and export of one run share it)."""
    return LaneKeepingEnv(cfg, max_steps, courses)


__all__ = ["LaneEnvConfig", "LaneKeepingEnv", "make_env", "resolve_track", "CourseSpec", "TrackSet"]


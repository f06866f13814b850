"""The lane-keeping job: config, `train` (PPO, seeds vmapped) and `evaluate` for the CLI.

A run on several courses (`env.tracks`, courses.py) writes the courses it trained on to
`courses.json` in its directory, and its evaluations during and after training drive the first
`eval.train_courses` of them. `mjxlab eval RUN --tracks FILE... --generate 1000-1031` evaluates on
held-out courses (generated seeds the run trained on are refused): per-course and pooled figures,
departures by segment type, and a gallery of trajectories, one panel per course.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab import config as config_lib
from mjxlab import parallel
from mjxlab.envs import wrap_for_training
from mjxlab.jobs import option
from mjxlab.nets.actor_critic import ActorCritic, NetworkConfig
from mjxlab.rl import ppo as ppo_lib
from mjxlab.run import loop as loop_lib
from mjxlab.run import plots
from mjxlab.run.checkpoint import BEST, Checkpointer, parse_selector
from mjxlab.run.rundir import RunDir

from . import courses as courses_lib
from . import evaluate as eval_lib
from .courses import CourseSpec
from .env import LaneEnvConfig, LaneKeepingEnv, make_env
from .robot import BACKENDS


@dataclass(frozen=True)
class ExportConfig:
    on_finish: bool = True  # export ONNX (+ parity report) at the end of training
    opset: int = 17
    parity_observations: int = 1000


@dataclass(frozen=True)
class Config:
    task: str = "lane_keeping"
    env: LaneEnvConfig = field(default_factory=LaneEnvConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    # the camera's pixels are 8-bit levels: the rollout keeps them as uint8 (a quarter of its memory)
    ppo: ppo_lib.PPOConfig = field(default_factory=lambda: ppo_lib.PPOConfig(rollout_obs="uint8_levels"))
    # keeps checkpoints/best, the checkpoint of the best periodic evaluation (`--checkpoint best`)
    loop: loop_lib.LoopConfig = field(default_factory=lambda: loop_lib.LoopConfig(best_metric="eval/progress_median"))
    eval: eval_lib.EvalConfig = field(default_factory=eval_lib.EvalConfig)
    export: ExportConfig = field(default_factory=ExportConfig)


@dataclass(frozen=True)
class EvalRequest:
    """`mjxlab eval RUN` of a lane_keeping run: every trained seed over the spawn catalogue."""

    track: str = option("", "another track file (default: the run's track)")
    tracks: tuple[str, ...] = option((), "held-out track files (or shipped names): per-course and pooled figures, a gallery")
    generate: str = option("", "held-out generated courses by seed, e.g. 1000-1031 (seeds the run trained on are refused)")
    seeds: int = option(0, "repeats of the spawn catalogue (0: the run's eval.seeds)")
    video: bool = option(True, "write a rollout GIF of seed 0")
    checkpoint: str = option("last", "last, best or a step number")
    backend: str = option("", "the robot to drive: mjx or kinematic (default: the run's), e.g. a policy trained on the "
                              "kinematic twin under MJX physics")


def build_network(cfg: Config) -> ActorCritic:
    return ActorCritic.from_config(cfg.network, action_size=1, std_init=cfg.ppo.std_init)


def policy_head(cfg: Config) -> ppo_lib.PolicyHead:
    """The policy as evaluation, video and export apply it (the trainer's own `PPO.policy`)."""
    return ppo_lib.PolicyHead(build_network(cfg), cfg.ppo.normalize_observations)


def build_ppo(cfg: Config) -> tuple[LaneKeepingEnv, ppo_lib.PPO]:
    env = make_env(cfg.env)
    return env, ppo_lib.make_train(cfg.ppo, wrap_for_training(env), build_network(cfg))


def policy_params(state: ppo_lib.TrainState) -> tuple:
    return (state.params, state.obs_stats)


def training_eval_courses(cfg: Config) -> tuple[CourseSpec, ...] | None:
    """The courses the evaluations during and after training drive: the first eval.train_courses of
    a run on several courses; None for a run on one track."""
    if cfg.env.tracks.empty:
        return None
    specs = courses_lib.course_specs(cfg.env.track, cfg.env.tracks)
    return specs[: cfg.eval.train_courses] if cfg.eval.train_courses > 0 else specs


def evaluation_courses(run: RunDir, cfg: Config, request: EvalRequest) -> tuple[CourseSpec, ...] | None:
    """The courses of an evaluation request; None: one track (the run's, or --track)."""
    if request.tracks or request.generate:
        if request.track:
            raise config_lib.ConfigError("eval takes --track (one track) or --tracks/--generate (held-out courses), not both")
        trained = courses_lib.training_seeds(run.path, cfg.env.tracks)
        return courses_lib.held_out_specs(tuple(request.tracks), request.generate, trained, cfg.env.tracks.generate)
    return None if request.track else training_eval_courses(cfg)


def make_evaluator(cfg: Config, repeats: int, track: str | None = None, courses: tuple[CourseSpec, ...] | None = None):
    """A jitted evaluation over (courses x) spawns x repeats, vmapped over trained seeds. One track
    is driven for eval.max_steps; on a set of courses each course's step cap lets a lap fit
    (`courses.lap_step_cap`: at least eval.max_steps)."""
    env_cfg = eval_lib.eval_env_config(cfg.env, cfg.eval, track)
    if courses:
        caps = tuple(courses_lib.lap_step_cap(spec.load(), cfg.eval.max_steps, cfg.env.forward_speed_mm_s, cfg.env.control_period_ms)
                     for spec in courses)
        env = make_env(env_cfg, max_steps=caps, courses=courses)
    else:
        env = make_env(env_cfg, max_steps=cfg.eval.max_steps)
    policy = policy_head(cfg).deterministic
    rollout = eval_lib.make_rollout(env, policy, repeats, env.max_steps, cfg.eval.trajectory_stride)
    return env, policy, jax.jit(jax.vmap(rollout))


def train(cfg: Config, run: RunDir, resume: bool = False) -> dict:
    env, ppo = build_ppo(cfg)
    if parallel.is_primary():  # which courses it trained on, for held-out evaluation
        record = courses_lib.course_record(env.course_specs, [w.track for w in env.courses])
        (run.path / courses_lib.COURSES_FILE).write_text(json.dumps(record, indent=1))
    eval_courses = training_eval_courses(cfg)
    eval_env, _, periodic = make_evaluator(cfg, cfg.eval.periodic_seeds, courses=eval_courses)
    seeds = cfg.loop.num_seeds

    def periodic_eval(state, chunk_index):
        params = parallel.host_readable(policy_params(state))
        episodes = jax.device_get(periodic(params, jax.random.split(jax.random.PRNGKey(chunk_index), seeds)))
        per_seed = [eval_lib.summarize_env({k: v[i] for k, v in episodes.items()}, eval_env) for i in range(seeds)]
        progress = [s["progress_median"] for s in per_seed]
        laps = [s["lap_completion_rate"] for s in per_seed]
        return {
            "eval/progress_median": float(np.median(progress)),
            "eval/lap_completion_rate": float(np.mean(laps)),
            # per seed, for `mjxlab sweep --summarise` (medians and IQR across seeds)
            "eval/progress_median_per_seed": [float(x) for x in progress],
            "eval/lap_completion_rate_per_seed": [float(x) for x in laps],
        }

    meta = {"config_hash": config_lib.config_hash(cfg)}
    state, summary = loop_lib.train_ppo(ppo, cfg.loop, run, periodic_eval, resume=resume, meta=meta,
                                        requested_env_steps=cfg.ppo.total_env_steps)
    state = state.replace(params=parallel.host_readable(state.params), obs_stats=parallel.host_readable(state.obs_stats))
    if not parallel.is_primary():
        return summary  # several hosts: the first writes the plots, the evaluation and the export
    print("plots: " + ", ".join(str(p) for p in plots.learning_curves(run)), flush=True)
    final = make_evaluator(cfg, cfg.eval.seeds, courses=eval_courses)  # compiled once for both evaluations
    summary["final_eval"] = evaluate(run, state=state, cfg=cfg, step=summary.get("env_steps"), evaluator=final)
    best = checkpoint_meta(run, "best")
    if best.get("env_steps") is not None and best["env_steps"] != summary.get("env_steps"):
        summary["final_eval_best"] = evaluate(run, EvalRequest(checkpoint="best"), cfg=cfg, evaluator=final)
    elif best:
        print(f"best checkpoint = the last one ({best.get('best_metric')} {best.get('best_value', float('nan')):.3g})")
        summary["final_eval_best"] = {**summary["final_eval"], "checkpoint": "best", "same_as_last": True}
    return summary  # `mjxlab.jobs.train` then exports (export.on_finish) and writes summary.json


def restore_policies(run: RunDir, cfg: Config, checkpoint: int | str | None = "last") -> tuple:
    """(params, obs_stats) of every trained seed, stacked [seeds, ...], from the run's checkpoint
    `checkpoint` (last | best | STEP): one restore for all seeds."""
    _, ppo = build_ppo(cfg)
    shapes = jax.eval_shape(jax.vmap(ppo.init), loop_lib.seed_keys(cfg.loop.seed, cfg.loop.num_seeds))
    ckpt = Checkpointer(run.checkpoints)
    try:
        restored, _ = ckpt.restore(loop_lib.learner_state(shapes), step=checkpoint)
    finally:
        ckpt.close()
    return jax.tree.map(jnp.asarray, (restored["params"], restored["obs_stats"]))


def restore_policy(run: RunDir, cfg: Config, seed_index: int = 0, checkpoint: int | str | None = "last") -> tuple:
    """(params, obs_stats) of one trained seed (see `restore_policies`)."""
    return jax.tree.map(lambda a: a[seed_index], restore_policies(run, cfg, checkpoint))


def checkpoint_meta(run: RunDir, which: str = "last") -> dict:
    """The metadata saved beside checkpoint `which` (last | best | STEP): its env_steps, and for
    best the metric and value it was kept for; {} when there is none."""
    selector = parse_selector(which)
    if not (run.checkpoints / BEST if selector == BEST else run.checkpoints).is_dir():
        return {}  # (not created here by opening it)
    ckpt = Checkpointer(run.checkpoints / BEST if selector == BEST else run.checkpoints)
    try:
        step = ckpt.latest_step() if selector in ("last", BEST) else int(selector)
        return ckpt.meta(step) if step is not None and step in ckpt.steps() else {}
    finally:
        ckpt.close()


def headline(summary: dict) -> str:
    """One line of the figures that matter: median progress, laps, intersection and crosswalk."""
    laps = round(summary["lap_completion_rate"] * summary["episodes"])
    lo, hi = summary["progress_iqr"]
    parts = [f"progress median {summary['progress_median']:.3f} (IQR {lo:.2f}-{hi:.2f})", f"laps {laps}/{summary['episodes']}"]
    for name in ("intersection", "crosswalk"):
        rate = summary.get(f"segment/{name}_success_rate")
        if rate is not None and np.isfinite(rate):
            parts.append(f"{name} {100 * rate:.0f}% of {summary[f'segment/{name}_attempts']}")
    return ", ".join(parts)


def evaluate(run: RunDir, request: EvalRequest = EvalRequest(), state: ppo_lib.TrainState | None = None,
             cfg: Config | None = None, step: int | None = None, evaluator: tuple | None = None) -> dict:
    """Full evaluation of every trained seed: of `state` (the last checkpoint's, at env steps
    `step`, at the end of training) or else of the request's checkpoint.

    Writes eval/<checkpoint>-<track>/ (`summary.json` pooled over seeds; per seed `seedI.json`,
    `seedI_episodes.json`, the failure histogram and trajectory plots; `rollout_seed0.gif`), so
    that evaluating another checkpoint or track never overwrites an earlier evaluation, prints what
    it evaluated and where it wrote, and returns the pooled summary. `evaluator` (from
    `make_evaluator` with the same config and track) saves a recompilation.
    """
    cfg = cfg or run.load_config()
    if request.seeds:
        cfg = replace(cfg, eval=replace(cfg.eval, seeds=request.seeds))
    if request.backend:
        if request.backend not in BACKENDS:
            raise config_lib.ConfigError(f"--backend {request.backend!r}: the lane robot is {' or '.join(map(repr, BACKENDS))}")
        cfg = replace(cfg, env=replace(cfg.env, backend=request.backend))
    track = request.track or None
    which = "last" if state is not None else parse_selector(request.checkpoint)
    courses = evaluation_courses(run, cfg, request)
    env, policy, rollout = evaluator or make_evaluator(cfg, cfg.eval.seeds, track, courses)
    if state is not None:
        params = policy_params(state)
    else:
        params = restore_policies(run, cfg, checkpoint=which)
        step = checkpoint_meta(run, which).get("env_steps")
    if courses is not None:
        return evaluate_courses(run, cfg, request, env, policy, rollout, params, which, step)
    num_seeds = jax.tree.leaves(params)[0].shape[0]
    track_name = Path(str(env.world.track.source)).stem
    out = run.eval / (f"{which}-{track_name}" + _variant(request))
    at = f" (env_steps {step:,})" if isinstance(step, int) else ""
    print(f"evaluating checkpoint {which}{at} on track {track_name}: {env.num_spawns} spawns x {cfg.eval.seeds} repeat(s) x "
          f"{num_seeds} seed(s), deterministic policy, up to {cfg.eval.max_steps} steps ...", flush=True)
    def summarize(episodes: dict) -> dict:
        return eval_lib.summarize(episodes, env.world)

    def write(i: int, episodes: dict, summary: dict) -> None:
        eval_lib.write_report(summary, episodes, env.world, out, tag=f"seed{i}")

    episodes, per_seed, overall = _rollout_per_seed_and_pooled(rollout, params, num_seeds, summarize, write)
    overall["per_seed_progress_median"] = [s["progress_median"] for s in per_seed]
    overall["per_seed_lap_completion_rate"] = [s["lap_completion_rate"] for s in per_seed]
    overall.update(track=str(env.world.track.source), checkpoint=which, env_steps=step, eval_dir=str(out),
                   headline=headline(overall))
    (out / "summary.json").write_text(json.dumps(overall, indent=1))
    print(f"  {overall['headline']}", flush=True)
    if request.video:
        one_params = jax.tree.map(lambda a: a[0], params)
        video = out / "rollout_seed0.gif"
        frames = eval_lib.write_video(env, policy, one_params, cfg.eval.video_steps or cfg.eval.max_steps, video)
        overall["video"] = str(video)
        print(f"  video: {frames} frames at {eval_lib.GIF_FRAME_MS} ms (spawn 0, the whole episode)" if not cfg.eval.video_steps
              else f"  video: {frames} frames at {eval_lib.GIF_FRAME_MS} ms (spawn 0)", flush=True)
    print(f"  written: {out}/", flush=True)
    return {k: v for k, v in overall.items() if not k.endswith("failure_histogram")}


def _variant(request: EvalRequest) -> str:
    """The eval folder's suffix for what the request changed: repeats, robot backend."""
    return (f"-x{request.seeds}" if request.seeds else "") + (f"-{request.backend}" if request.backend else "")


def _rollout_per_seed_and_pooled(rollout, params, num_seeds: int, summarize, write) -> tuple[dict, list[dict], dict]:
    """The deterministic eval rollout of every trained seed: each seed summarised and written
    (`write(i, episodes, summary)`), then the episodes of all seeds pooled and summarised.
    Returns (episodes [seed, ...], per-seed summaries, pooled summary)."""
    episodes = jax.device_get(rollout(params, jax.random.split(jax.random.PRNGKey(12345), num_seeds)))
    per_seed = []
    for i in range(num_seeds):
        one = {k: v[i] for k, v in episodes.items()}
        per_seed.append(summarize(one))
        write(i, one, per_seed[-1])
    pooled = {k: np.concatenate([v[i] for i in range(num_seeds)]) for k, v in episodes.items()}
    return episodes, per_seed, summarize(pooled)


def evaluate_courses(run: RunDir, cfg: Config, request: EvalRequest, env: LaneKeepingEnv, policy, rollout, params,
                     which: str, step: int | None) -> dict:
    """Evaluation on several courses (`evaluate` with --tracks/--generate, or a run on a course set):
    writes eval/<checkpoint>-courses-<label>/ (`summary.json`: pooled over seeds and courses, with
    `per_course`; `seedI_episodes.json`; `gallery.png`, seed 0's trajectories, one panel per course)."""
    names = [spec.name for spec in env.course_specs]
    identity = lambda spec: spec.seed if spec.seed is not None else str(Path(spec.file).resolve())  # noqa: E731
    trained = {identity(spec) for spec in courses_lib.course_specs(cfg.env.track, cfg.env.tracks)}
    label = courses_lib.courses_label(env.course_specs)
    out = run.eval / (f"{which}-courses-{label}" + _variant(request))
    num_seeds = jax.tree.leaves(params)[0].shape[0]
    spawns = sum(len(w.spawns) for w in env.courses)
    at = f" (env_steps {step:,})" if isinstance(step, int) else ""
    print(f"evaluating checkpoint {which}{at} on {env.num_courses} course(s) {label}: {spawns} spawns x {cfg.eval.seeds} repeat(s) x "
          f"{num_seeds} seed(s), deterministic policy, up to {min(env.step_caps)}-{max(env.step_caps)} steps (a lap fits) ...", flush=True)
    def summarize(episodes: dict) -> dict:
        return eval_lib.summarize_courses(episodes, env.courses, names)

    def write(i: int, episodes: dict, summary: dict) -> None:
        eval_lib.write_episodes(episodes, out / f"seed{i}_episodes.json")

    episodes, per_seed, overall = _rollout_per_seed_and_pooled(rollout, params, num_seeds, summarize, write)
    for figures, spec, cap in zip(overall["per_course"], env.course_specs, env.step_caps):
        figures.update(step_cap=cap, trained_on=identity(spec) in trained)
    overall["per_seed_progress_median"] = [s["progress_median"] for s in per_seed]
    overall["per_seed_lap_completion_rate"] = [s["lap_completion_rate"] for s in per_seed]
    overall.update(courses_label=label, checkpoint=which, env_steps=step, eval_dir=str(out), headline=headline(overall))
    gallery = out / "gallery.png"
    eval_lib.plot_course_gallery(env.courses, {k: v[0] for k, v in episodes.items()}, per_seed[0], gallery)
    overall["gallery"] = str(gallery)
    (out / "summary.json").write_text(json.dumps(overall, indent=1))
    for c in overall["per_course"]:
        laps = round(c["lap_completion_rate"] * c["episodes"])
        print(f"  {c['course']:>14}: progress median {c['progress_median']:.3f}, laps {laps}/{c['episodes']}"
              + (" (trained on)" if c["trained_on"] else ""), flush=True)
    types = ", ".join(f"{t} {overall[f'departures/{t}']}" for t in eval_lib.SEGMENT_TYPES if overall[f"departures/{t}"])
    print(f"  pooled: {overall['headline']}; failures by segment: {types or 'none'}", flush=True)
    print(f"  written: {out}/ (gallery.png)", flush=True)
    return overall

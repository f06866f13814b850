"""Seed-004 evaluation: the deterministic policy from every spawn of both lanes, several seeds.

Metrics per episode: normalised progress (fraction of the lane's boxes traversed in sequence),
lap completion, lane departures, stuck terminations, the box where it failed, and whether it got
through the intersection and the crosswalk when it reached them. Summaries are medians and IQRs;
plots are the failure histogram by box (the seed's figures 3.1/3.2), trajectories on the track
map, and a short video (top-down beside the camera).

Every box has a segment type (`box_segment_types`: straight, curve by radius band, crossing,
zebra), and a summary counts where failed episodes ended by type, against the boxes of that
type driven. On several courses (`mjxlab eval RUN --tracks ... | --generate ...`), one program
rolls out every (course, spawn) pair; `summarize_courses` gives each course's figures and the
pooled ones, `plot_course_gallery` one panel of trajectories per course. Each course's step cap
lets a lap fit (`courses.lap_step_cap`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.run.plots import subplots
from mjxlab_deploy.lanesim import rules
from mjxlab_deploy.lanesim.world import DomainRandomization, LaneWorld

from .courses import TrackSet
from .env import LaneEnvConfig, LaneKeepingEnv


@dataclass(frozen=True)
class EvalConfig:
    seeds: int = 3  # repeats of the whole spawn catalogue
    max_steps: int = rules.EVAL_MAX_STEPS
    randomization: bool = True  # evaluate under the training env's domain randomisation
    periodic_seeds: int = 1  # repeats used by the evaluations during training
    train_courses: int = 8  # a run on several courses: its first N drive the evaluations during and after training (0: all)
    trajectory_stride: int = 5
    video_steps: int = 0  # frames of the rollout GIF; 0: the whole episode (a lap, or until it ends, at most max_steps)


GIF_FRAME_MS = 100  # one frame per control period: the GIF plays in real time


PolicyFn = Callable[[Any, jax.Array], jax.Array]  # (policy params, obs [B,1,H,W]) -> tanh(mu) [B, 1] (`ppo.PolicyHead.deterministic`)


def eval_env_config(env_cfg: LaneEnvConfig, eval_cfg: EvalConfig, track: str | None = None) -> LaneEnvConfig:
    """The env evaluation drives: the training env (without randomisation unless eval.randomization),
    on `track` alone when one is given."""
    cfg = env_cfg if eval_cfg.randomization else replace(env_cfg, randomization=DomainRandomization())
    return replace(cfg, track=track, tracks=TrackSet()) if track else cfg


def summarize_env(episodes: dict, env: LaneKeepingEnv) -> dict:
    """`summarize` on a one-course env, `summarize_courses` (pooled and per course) on several."""
    if env.num_courses == 1:
        return summarize(episodes, env.world)
    return summarize_courses(episodes, env.courses, [spec.name for spec in env.course_specs])


def make_rollout(env: LaneKeepingEnv, policy: PolicyFn, repeats: int, max_steps: int, stride: int):
    """A jittable `rollout(policy_params, rng) -> per-episode arrays` over every course's spawns x
    repeats (course by course, spawns in catalogue order), at the env's final steering limit (no
    trainer writes its curriculum progress here). Each episode ends at its course's step cap."""
    counts = [len(w.spawns) for w in env.courses]
    course_index = jnp.tile(jnp.concatenate([jnp.full(n, c, jnp.int32) for c, n in enumerate(counts)]), repeats)
    spawn_index = jnp.tile(jnp.concatenate([jnp.arange(n) for n in counts]), repeats)
    num = spawn_index.shape[0]

    def rollout(policy_params, rng):
        rngs = jax.random.split(rng, num)
        state = jax.vmap(env.reset_at)(rngs, spawn_index, course_index)

        def step(carry, t):
            state, finished, departures = carry
            action = policy(policy_params, state.obs)
            new = jax.vmap(env.step)(state, action)
            keep_old = lambda old, nw: jnp.where(finished.reshape((-1,) + (1,) * (nw.ndim - 1)), old, nw)  # noqa: E731
            new = jax.tree.map(keep_old, state, new)
            departures = departures + (new.info["outside"] & ~state.info["outside"] & ~finished)
            finished = finished | new.done.astype(bool)
            x, y, _ = jax.vmap(env.pose)(new)
            return (new, finished, departures), jnp.stack([x, y], axis=-1)

        init = (state, jnp.zeros(num, bool), jnp.zeros(num, jnp.int32))
        (state, finished, departures), xy = jax.lax.scan(step, init, jnp.arange(max_steps))
        rs = state.info["rules"]
        return dict(
            progress=state.metrics["progress"],
            lap_complete=state.metrics["lap_complete"],
            stuck=state.metrics["stuck"],
            departed=state.metrics["departed"],
            stalled=state.metrics["stalled"],
            steps=rs["step"],
            n_visited=rs["n_visited"],
            spawn_box=rs["spawn_idx"],
            failure_box=state.info["failure_box"],
            course=state.info["course"],
            lane=state.info["lane"],
            spawn=state.info["spawn"],
            departures=departures,
            episode_return=state.metrics["episode_return"],
            trajectory=jnp.swapaxes(xy[::stride], 0, 1),
        )

    return rollout


def _crosswalk_boxes(track, centroids: np.ndarray) -> list[np.ndarray]:
    """Indices of the boxes of a lane (centroids [N, 2]) on each crosswalk."""
    return [np.nonzero(np.hypot(centroids[:, 0] - cw["center"][0], centroids[:, 1] - cw["center"][1]) < cw["length"] / 2 + track.box_length)[0]
            for cw in track.crosswalks]


def segment_boxes(world: LaneWorld) -> dict[str, list[tuple[int, int, int]]]:
    """(lane, box before, box after) of every intersection pass and crosswalk, per lane."""
    track = world.track
    out: dict[str, list[tuple[int, int, int]]] = {"intersection": [], "crosswalk": []}
    for lane_index, lane in enumerate(track.lane_names):
        boxes = track.boxes(lane)
        c = boxes.centroids
        gaps = np.hypot(*(np.roll(c, -1, axis=0) - c).T)
        for i in np.nonzero(gaps > 1.8 * track.box_length)[0]:
            out["intersection"].append((lane_index, int(i), int((i + 1) % len(boxes))))
        for inside in _crosswalk_boxes(track, c):
            if len(inside):
                out["crosswalk"].append((lane_index, int((inside.min() - 1) % len(boxes)), int((inside.max() + 1) % len(boxes))))
    return out


# Segment types of boxes: curves banded by the lane centre line's radius; a box that bends less
# than the last band's radius is straight; crossing (the boxes either side of the intersection)
# and zebra (boxes on a crosswalk) take precedence over the shape.
RADIUS_BANDS_MM = (1000.0, 2000.0, 5000.0)
SEGMENT_TYPES = ("straight", "curve_r<1m", "curve_r1-2m", "curve_r2-5m", "crossing", "zebra")


def box_segment_types(world: LaneWorld) -> list[np.ndarray]:
    """Per lane, the index into SEGMENT_TYPES of every box, from the turn between its back and front edges."""
    track = world.track
    out = []
    for lane in track.lane_names:
        q = track.boxes(lane).corners  # [N, 4, 2]: right-back, right-front, left-front, left-back
        back, front = q[:, 3] - q[:, 0], q[:, 2] - q[:, 1]
        turn = np.angle(np.exp(1j * (np.arctan2(front[:, 1], front[:, 0]) - np.arctan2(back[:, 1], back[:, 0]))))
        length = np.hypot(*(q[:, [1, 2]].mean(axis=1) - q[:, [0, 3]].mean(axis=1)).T)
        radius = length / np.maximum(np.abs(turn), 1e-9)
        types = np.where(radius >= RADIUS_BANDS_MM[-1], 0, 1 + np.searchsorted(RADIUS_BANDS_MM, radius, side="right"))
        types = np.minimum(types, len(RADIUS_BANDS_MM)).astype(np.int32)
        for inside in _crosswalk_boxes(track, q.mean(axis=1)):
            types[inside] = SEGMENT_TYPES.index("zebra")
        out.append(types)
    for lane_index, before, after in segment_boxes(world)["intersection"]:
        out[lane_index][[before, after]] = SEGMENT_TYPES.index("crossing")
    return out


def _reached(box, spawn_box, n_visited, num_boxes):
    return np.mod(box - spawn_box, num_boxes) < n_visited


def segment_counts(ep: dict, world: LaneWorld) -> dict[str, int]:
    """Counts that pool over courses by summing: intersection/crosswalk attempts and successes, and
    per segment type the failed episodes that ended in it and the boxes of it driven."""
    num_boxes = np.asarray(world.geometry.num_boxes)[ep["lane"]]
    out: dict[str, int] = {}
    for name, segments in segment_boxes(world).items():
        attempts = successes = 0
        for lane_index, before, after in segments:
            sel = ep["lane"] == lane_index
            reached_before = _reached(before, ep["spawn_box"][sel], ep["n_visited"][sel], num_boxes[sel])
            # a spawn inside the segment does not count as an attempt
            spawned_between = np.mod(after - ep["spawn_box"][sel], num_boxes[sel]) < np.mod(after - before, num_boxes[sel])
            attempted = reached_before & ~spawned_between
            attempts += int(attempted.sum())
            successes += int((attempted & _reached(after, ep["spawn_box"][sel], ep["n_visited"][sel], num_boxes[sel])).sum())
        out[f"{name}_attempts"], out[f"{name}_successes"] = attempts, successes
    types = box_segment_types(world)
    failed = (ep["departed"] > 0.5) | (ep["stuck"] > 0.5) | (ep["stalled"] > 0.5)
    failures = np.zeros(len(SEGMENT_TYPES), np.int64)
    driven = np.zeros(len(SEGMENT_TYPES), np.int64)
    for i in range(len(ep["lane"])):
        lane_types = types[int(ep["lane"][i])]
        visited = np.mod(int(ep["spawn_box"][i]) + np.arange(int(ep["n_visited"][i])), len(lane_types))
        driven += np.bincount(lane_types[visited], minlength=len(SEGMENT_TYPES))
        if failed[i]:
            failures[lane_types[int(ep["failure_box"][i])]] += 1
    for k, name in enumerate(SEGMENT_TYPES):
        out[f"{name}_failures"], out[f"{name}_boxes_driven"] = int(failures[k]), int(driven[k])
    return out


def segment_rates(counts: dict[str, int]) -> dict:
    """Success rates of intersection and crosswalk passes; failures by segment type, also per 100 boxes of it driven."""
    out: dict = {}
    for name in ("intersection", "crosswalk"):
        attempts = counts[f"{name}_attempts"]
        out[f"segment/{name}_attempts"] = attempts
        out[f"segment/{name}_success_rate"] = counts[f"{name}_successes"] / attempts if attempts else float("nan")
    for name in SEGMENT_TYPES:
        failures, driven = counts[f"{name}_failures"], counts[f"{name}_boxes_driven"]
        out[f"departures/{name}"] = failures
        out[f"departures/{name}_boxes_driven"] = driven
        out[f"departures/{name}_per_100_boxes"] = 100.0 * failures / driven if driven else float("nan")
    return out


def _episode_figures(ep: dict) -> dict:
    q = lambda a: [float(np.percentile(a, 25)), float(np.percentile(a, 75))]  # noqa: E731
    return {
        "episodes": int(len(ep["progress"])),
        "progress_median": float(np.median(ep["progress"])),
        "progress_iqr": q(ep["progress"]),
        "progress_mean": float(np.mean(ep["progress"])),
        "lap_completion_rate": float(np.mean(ep["lap_complete"])),
        "stuck_rate": float(np.mean(ep["stuck"])),
        "departure_termination_rate": float(np.mean(ep["departed"])),
        "stall_termination_rate": float(np.mean(ep["stalled"])),  # env.stall_limit_steps
        "lane_departures_mean": float(np.mean(ep["departures"])),
        "return_median": float(np.median(ep["episode_return"])),
    }


def _lane_figures(ep: dict, lane_names: list[str]) -> dict:
    out = {}
    for lane_index, lane in enumerate(lane_names):
        sel = ep["lane"] == lane_index
        out[f"{lane}/progress_median"] = float(np.median(ep["progress"][sel])) if sel.any() else float("nan")
        out[f"{lane}/lap_completion_rate"] = float(np.mean(ep["lap_complete"][sel])) if sel.any() else float("nan")
    return out


def summarize(episodes: dict, world: LaneWorld) -> dict:
    """Medians, IQRs, rates, per-lane failure histograms, segment success and departures by segment type (one course)."""
    ep = {k: np.asarray(v) for k, v in episodes.items() if k != "trajectory"}
    out = {**_episode_figures(ep), **_lane_figures(ep, world.lane_names)}
    for lane_index, lane in enumerate(world.lane_names):
        failed = (ep["lane"] == lane_index) & (ep["lap_complete"] < 0.5)
        hist = np.bincount(ep["failure_box"][failed], minlength=int(np.asarray(world.geometry.num_boxes)[lane_index]))
        out[f"{lane}/failure_histogram"] = hist.tolist()
    out.update(segment_rates(segment_counts(ep, world)))
    return out


def split_by_course(episodes: dict, num_courses: int) -> list[dict]:
    """The episodes of each course (`episodes["course"]`), arrays in numpy."""
    ep = {k: np.asarray(v) for k, v in episodes.items()}
    return [{k: v[ep["course"] == c] for k, v in ep.items()} for c in range(num_courses)]


def summarize_courses(episodes: dict, worlds: list[LaneWorld], names: list[str]) -> dict:
    """Pooled figures over every course's episodes, and each course's own (`per_course`)."""
    ep = {k: np.asarray(v) for k, v in episodes.items() if k != "trajectory"}
    out = {**_episode_figures(ep), **_lane_figures(ep, worlds[0].lane_names)}
    pooled: dict[str, int] = {}
    per_course = []
    for name, world, one in zip(names, worlds, split_by_course(ep, len(worlds))):
        counts = segment_counts(one, world)
        pooled = {k: pooled.get(k, 0) + v for k, v in counts.items()}
        per_course.append({"course": name, "track": str(world.track.source), **_episode_figures(one), **_lane_figures(one, world.lane_names),
                           **{k: v for k, v in segment_rates(counts).items() if k.startswith("segment/")}})
    out.update(segment_rates(pooled))
    out["courses"] = len(worlds)
    out["course_progress_median_median"] = float(np.median([c["progress_median"] for c in per_course]))
    out["per_course"] = per_course
    return out


# ----------------------------------------------------------------------------- plots


def plot_failure_histogram(summary: dict, lanes: list[str], path: Path) -> None:
    fig, axes = subplots(len(lanes), 1, figsize=(10, 2.6 * len(lanes)), squeeze=False)
    for ax, lane in zip(axes[:, 0], lanes):
        hist = np.asarray(summary[f"{lane}/failure_histogram"], dtype=float)
        total = max(1.0, summary["episodes"] / len(lanes))
        ax.bar(np.arange(len(hist)), 100 * hist / total, color="tab:red")
        ax.set_xlim(-0.5, len(hist) - 0.5)
        if not hist.any():
            ax.set_ylim(0, 100)
            ax.text(0.5, 0.5, "no failures", transform=ax.transAxes, ha="center", va="center", fontsize=14, color="tab:green")
        ax.set_ylabel("% episodes failed")
        ax.set_title(f"{lane} lane: failures by box (lap completion {100 * summary[f'{lane}/lap_completion_rate']:.0f}%)")
    axes[-1, 0].set_xlabel("box id")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _draw_trajectories(ax, world: LaneWorld, episodes: dict, level_index: int = 1) -> None:
    """The course's floor texture and the episodes' paths (green: lap; orange: none, ending at a red x)."""
    tex = world.camera.texture
    level = tex.levels[level_index]
    scale = tex.texel * 2**level_index
    x0, y0 = tex.origin
    ax.imshow(level, origin="lower", extent=(x0, x0 + level.shape[1] * scale, y0, y0 + level.shape[0] * scale), cmap="gray", vmin=0, vmax=1)
    traj = np.asarray(episodes["trajectory"])
    lap = np.asarray(episodes["lap_complete"]) > 0.5
    for i in range(len(traj)):
        ax.plot(traj[i, :, 0], traj[i, :, 1], lw=0.8, color="tab:green" if lap[i] else "tab:orange", alpha=0.7)
        ax.plot(traj[i, -1, 0], traj[i, -1, 1], "x", color="tab:red", ms=4) if not lap[i] else None


def plot_trajectories(world: LaneWorld, episodes: dict, path: Path) -> None:
    fig, ax = subplots(figsize=(7, 7))
    _draw_trajectories(ax, world, episodes)
    ax.set_title("evaluation trajectories (green: lap completed; orange: no lap, ending at the red x)", fontsize=10)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_course_gallery(worlds: list[LaneWorld], episodes: dict, summary: dict, path: Path, columns: int = 4) -> None:
    """One panel of trajectories per course (4 columns: 4x4 for 16 courses, 8x4 for 32), titled
    with the course's median progress and laps."""
    rows = -(-len(worlds) // columns)
    fig, axes = subplots(rows, columns, figsize=(3.2 * columns, 3.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, world, one, figures in zip(axes.ravel(), worlds, split_by_course(episodes, len(worlds)), summary["per_course"]):
        _draw_trajectories(ax, world, one, level_index=2)
        laps = round(figures["lap_completion_rate"] * figures["episodes"])
        ax.set_title(f"{figures['course']}: progress {figures['progress_median']:.2f}, laps {laps}/{figures['episodes']}", fontsize=8)
    fig.suptitle(f"{len(worlds)} courses: pooled progress median {summary['progress_median']:.3f}, "
                 f"laps {100 * summary['lap_completion_rate']:.0f}% (green: lap; orange: none, ending at the red x)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)


def write_video(env: LaneKeepingEnv, policy: PolicyFn, policy_params, steps: int, path: Path, spawn: int = 0) -> int:
    """A rollout from `spawn` of up to `steps` control periods, cut where the episode ends (a lap,
    or a termination): top-down crop of the floor (robot centred) beside the camera frame, one
    frame per period at GIF_FRAME_MS. Returns the number of frames."""
    import imageio.v2 as imageio

    def run(rng):
        state = env.reset_at(rng, jnp.asarray(spawn))

        def step(s, _):
            n = env.step(s, policy(policy_params, s.obs[None])[0])
            x, y, yaw = env.pose(s)
            return n, (s.obs[0], jnp.stack([x, y, yaw]), n.done)

        return jax.lax.scan(step, state, None, steps)[1]

    frames, poses, done = (np.asarray(a) for a in jax.jit(run)(jax.random.PRNGKey(0)))
    ended = np.flatnonzero(done > 0)
    length = int(ended[0]) + 1 if len(ended) else len(frames)  # through the step that ended it
    tex = env.world.camera.texture
    level = tex.levels[1]
    scale = tex.texel * 2
    half = 80
    padded = np.pad(level, half, constant_values=tex.background)
    out = []
    for frame, (x, y, yaw) in zip(frames[:length], poses[:length]):
        j = int((x - tex.origin[0]) / scale)
        i = int((y - tex.origin[1]) / scale)
        crop = padded[i : i + 2 * half, j : j + 2 * half][::-1].copy()
        for r in range(8):
            cx = int(half + np.cos(yaw) * r)
            cy = int(half - np.sin(yaw) * r)
            crop[max(cy - 1, 0) : cy + 2, max(cx - 1, 0) : cx + 2] = 1.0
        cam = np.repeat(np.repeat(frame, 160 // frame.shape[1], axis=1), 120 // frame.shape[0], axis=0) if frame.shape[1] < 160 else frame
        cam = np.pad(cam, ((0, 2 * half - cam.shape[0]), (0, 0)), constant_values=0.0)
        out.append((np.concatenate([crop, np.ones((2 * half, 2)), cam], axis=1) * 255).astype(np.uint8))
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, out, duration=GIF_FRAME_MS, loop=0)  # pillow's GIF writer: milliseconds per frame
    return len(out)


def write_episodes(episodes: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in episodes.items() if k != "trajectory"}))


def write_report(summary: dict, episodes: dict, world: LaneWorld, out_dir: Path, tag: str = "eval") -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{tag}.json").write_text(json.dumps(summary, indent=1))
    write_episodes(episodes, out_dir / f"{tag}_episodes.json")
    plot_failure_histogram(summary, world.lane_names, out_dir / f"{tag}_failure_histogram.png")
    plot_trajectories(world, episodes, out_dir / f"{tag}_trajectories.png")

"""Seed-004 evaluation: the deterministic policy from every spawn of both lanes, several seeds.

Metrics per episode: normalised progress (fraction of the lane's boxes traversed in sequence),
lap completion, lane departures, stuck terminations, the box where it failed, and whether it got
through the intersection and the crosswalk when it reached them. Summaries are medians and IQRs;
plots are the failure histogram by box (the seed's figures 3.1/3.2), trajectories on the track
map, and a short video (top-down beside the camera).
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
from mjxlab_deploy.lanesim.world import DomainRandomization

from .env import LaneEnvConfig, LaneKeepingEnv


@dataclass(frozen=True)
class EvalConfig:
    seeds: int = 3  # repeats of the whole spawn catalogue
    max_steps: int = rules.EVAL_MAX_STEPS
    randomization: bool = True  # evaluate under the training env's domain randomisation
    periodic_seeds: int = 1  # repeats used by the evaluations during training
    trajectory_stride: int = 5
    video_steps: int = 0  # frames of the rollout GIF; 0: the whole episode (a lap, or until it ends, at most max_steps)


GIF_FRAME_MS = 100  # one frame per control period: the GIF plays in real time


PolicyFn = Callable[[Any, jax.Array], jax.Array]  # (policy params, obs [B,1,H,W]) -> tanh(mu) [B, 1] (`ppo.PolicyHead.deterministic`)


def eval_env_config(env_cfg: LaneEnvConfig, eval_cfg: EvalConfig, track: str | None = None) -> LaneEnvConfig:
    cfg = env_cfg if eval_cfg.randomization else replace(env_cfg, randomization=DomainRandomization())
    return replace(cfg, track=track) if track else cfg


def make_rollout(env: LaneKeepingEnv, policy: PolicyFn, repeats: int, max_steps: int, stride: int):
    """A jittable `rollout(policy_params, rng) -> per-episode arrays` over spawns x repeats, at the
    env's final steering limit (no trainer writes its curriculum progress here)."""
    spawn_index = jnp.tile(jnp.arange(env.num_spawns), repeats)
    num = spawn_index.shape[0]

    def rollout(policy_params, rng):
        rngs = jax.random.split(rng, num)
        state = jax.vmap(lambda r, s: env.reset_at(r, s))(rngs, spawn_index)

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
            steps=rs["step"],
            n_visited=rs["n_visited"],
            spawn_box=rs["spawn_idx"],
            failure_box=state.info["failure_box"],
            lane=state.info["lane"],
            spawn=state.info["spawn"],
            departures=departures,
            episode_return=state.metrics["episode_return"],
            trajectory=jnp.swapaxes(xy[::stride], 0, 1),
        )

    return rollout


def segment_boxes(env: LaneKeepingEnv) -> dict[str, list[tuple[int, int, int]]]:
    """(lane, box before, box after) of every intersection pass and crosswalk, per lane."""
    track = env.world.track
    out: dict[str, list[tuple[int, int, int]]] = {"intersection": [], "crosswalk": []}
    for lane_index, lane in enumerate(track.lane_names):
        boxes = track.boxes(lane)
        c = boxes.centroids
        gaps = np.hypot(*(np.roll(c, -1, axis=0) - c).T)
        for i in np.nonzero(gaps > 1.8 * track.box_length)[0]:
            out["intersection"].append((lane_index, int(i), int((i + 1) % len(boxes))))
        for cw in track.crosswalks:
            d = np.hypot(c[:, 0] - cw["center"][0], c[:, 1] - cw["center"][1])
            inside = np.nonzero(d < cw["length"] / 2 + track.box_length)[0]
            if len(inside):
                out["crosswalk"].append((lane_index, int((inside.min() - 1) % len(boxes)), int((inside.max() + 1) % len(boxes))))
    return out


def _reached(box, spawn_box, n_visited, num_boxes):
    return np.mod(box - spawn_box, num_boxes) < n_visited


def summarize(episodes: dict, env: LaneKeepingEnv) -> dict:
    """Medians, IQRs, rates, per-lane failure histograms and segment success."""
    ep = {k: np.asarray(v) for k, v in episodes.items() if k != "trajectory"}
    num_boxes = np.asarray(env.world.geometry.num_boxes)[ep["lane"]]
    q = lambda a: [float(np.percentile(a, 25)), float(np.percentile(a, 75))]  # noqa: E731
    out = {
        "episodes": int(len(ep["progress"])),
        "progress_median": float(np.median(ep["progress"])),
        "progress_iqr": q(ep["progress"]),
        "progress_mean": float(np.mean(ep["progress"])),
        "lap_completion_rate": float(np.mean(ep["lap_complete"])),
        "stuck_rate": float(np.mean(ep["stuck"])),
        "departure_termination_rate": float(np.mean(ep["departed"])),
        "lane_departures_mean": float(np.mean(ep["departures"])),
        "return_median": float(np.median(ep["episode_return"])),
    }
    for lane_index, lane in enumerate(env.world.lane_names):
        sel = ep["lane"] == lane_index
        failed = sel & (ep["lap_complete"] < 0.5)
        hist = np.bincount(ep["failure_box"][failed], minlength=int(np.asarray(env.world.geometry.num_boxes)[lane_index]))
        out[f"{lane}/progress_median"] = float(np.median(ep["progress"][sel]))
        out[f"{lane}/lap_completion_rate"] = float(np.mean(ep["lap_complete"][sel]))
        out[f"{lane}/failure_histogram"] = hist.tolist()
    for name, segments in segment_boxes(env).items():
        attempts = successes = 0
        for lane_index, before, after in segments:
            sel = ep["lane"] == lane_index
            reached_before = _reached(before, ep["spawn_box"][sel], ep["n_visited"][sel], num_boxes[sel])
            # a spawn inside the segment does not count as an attempt
            spawned_between = np.mod(after - ep["spawn_box"][sel], num_boxes[sel]) < np.mod(after - before, num_boxes[sel])
            attempted = reached_before & ~spawned_between
            attempts += int(attempted.sum())
            successes += int((attempted & _reached(after, ep["spawn_box"][sel], ep["n_visited"][sel], num_boxes[sel])).sum())
        out[f"segment/{name}_attempts"] = attempts
        out[f"segment/{name}_success_rate"] = successes / attempts if attempts else float("nan")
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


def plot_trajectories(env: LaneKeepingEnv, episodes: dict, path: Path) -> None:
    tex = env.world.camera.texture
    level = tex.levels[1]
    x0, y0 = tex.origin
    extent = (x0, x0 + level.shape[1] * tex.texel * 2, y0, y0 + level.shape[0] * tex.texel * 2)
    fig, ax = subplots(figsize=(7, 7))
    ax.imshow(level, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
    traj = np.asarray(episodes["trajectory"])
    lap = np.asarray(episodes["lap_complete"]) > 0.5
    for i in range(len(traj)):
        ax.plot(traj[i, :, 0], traj[i, :, 1], lw=0.8, color="tab:green" if lap[i] else "tab:orange", alpha=0.7)
        ax.plot(traj[i, -1, 0], traj[i, -1, 1], "x", color="tab:red", ms=4) if not lap[i] else None
    ax.set_title("evaluation trajectories (green: lap completed; orange: no lap, ending at the red x)", fontsize=10)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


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


def write_report(summary: dict, episodes: dict, env: LaneKeepingEnv, out_dir: Path, tag: str = "eval") -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{tag}.json").write_text(json.dumps(summary, indent=1))
    per_episode = {k: np.asarray(v).tolist() for k, v in episodes.items() if k != "trajectory"}
    (out_dir / f"{tag}_episodes.json").write_text(json.dumps(per_episode))
    plot_failure_histogram(summary, env.world.lane_names, out_dir / f"{tag}_failure_histogram.png")
    plot_trajectories(env, episodes, out_dir / f"{tag}_trajectories.png")

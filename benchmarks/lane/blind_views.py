"""What a lane policy steers where its camera sees no marking (issue: framework point 3).

    python benchmarks/lane/blind_views.py RUN [--checkpoint best --checkpoint 819200 ...] [--stride 6]

Along each lane's centre line of the run's track (poses on the line, heading along it), render the
run's camera frame (no randomisation), and compare the deterministic steering of each checkpoint
with the yaw rate the centre line asks for at the robot's speed. A view is *blind* when no pixel
of its lower half is brighter than the road, so it shows no marking and no road edge (on the
default track: the unmarked crossing): a memoryless policy must give one answer to all such views,
whatever the road does next. Writes benchmarks/results/lane_blind_views_<name>.json
and a plot beside it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mjxlab.run import provenance as prov
from mjxlab.run.rundir import RunDir
from mjxlab.tasks.lane_keeping import job as lane_job
from mjxlab.tasks.lane_keeping.env import resolve_track
from mjxlab_deploy.lanesim.camera import CameraSpec
from mjxlab_deploy.lanesim.track import Track
from mjxlab_deploy.lanesim.world import DomainRandomization, LaneWorld, episode_params

REPO = Path(__file__).resolve().parents[2]
MARKING = 0.3  # pixel value in [0, 1]: road 0.12; a marking (or the floor beyond the road, 0.55) is brighter


def centreline_poses(points: np.ndarray, stride: int, speed_mm_s: float):
    """(x, y, yaw rad) every `stride` points of a closed polyline, and the yaw rate (deg/s) it asks for."""
    nxt = np.roll(points, -1, axis=0)
    yaw = np.arctan2(nxt[:, 1] - points[:, 1], nxt[:, 0] - points[:, 0])
    seg = np.hypot(*(nxt - points).T)
    turn = np.degrees(np.angle(np.exp(1j * (np.roll(yaw, -1) - yaw))))  # per segment, wrapped
    rate = turn / np.maximum(seg, 1e-6) * speed_mm_s
    k = 4 * stride  # smooth the curvature over +-2 strides
    rate = np.convolve(np.concatenate([rate[-k:], rate, rate[:k]]), np.ones(2 * k + 1) / (2 * k + 1), "same")[k:-k]
    idx = np.arange(0, len(points), stride)
    return points[idx, 0], points[idx, 1], yaw[idx], rate[idx]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("--checkpoint", action="append", default=None, help="last | best | STEP (repeatable; default: best and last)")
    p.add_argument("--stride", type=int, default=6, help="every Nth centre-line point (points are ~20 mm apart)")
    p.add_argument("--name", default=None, help="record name (default: the run directory's name)")
    args = p.parse_args(argv)
    run = RunDir(args.run)
    cfg = run.load_config()
    cam = cfg.env.camera
    track_path = resolve_track(cfg.env.track)
    track = Track.load(track_path)
    world = LaneWorld.from_track(track_path, CameraSpec(width=cam.width, height=cam.height), cfg.env.texel_mm)
    params = episode_params(np, np.full(DomainRandomization.NUM_DRAWS, 0.5), DomainRandomization(), world.camera.spec)
    head = lane_job.policy_head(cfg)
    limit = cfg.env.steer_limit_end_deg
    checkpoints = args.checkpoint or ["best", "last"]
    record = prov.record_header(sys.argv, REPO, "CPU") | {
        "benchmark": "lane_blind_views", "run": str(args.run), "track": str(track_path), "camera": f"{cam.height}x{cam.width}",
        "blind_rule": f"no pixel >= {MARKING} in the lower half of the frame", "steering_limit_deg_s": limit, "lanes": {}}
    policies = {ck: lane_job.restore_policy(run, cfg, checkpoint=ck) for ck in checkpoints}  # each restore builds the env
    consts = world.camera.constants(np)
    for lane, points in track.lanes.items():
        x, y, yaw, need = centreline_poses(np.asarray(points, float), args.stride, cfg.env.forward_speed_mm_s)
        frames = np.asarray(world.observe(np, consts, x, y, yaw,
                                          {k: np.repeat(np.asarray(v)[None], len(x), 0) for k, v in params.items()},
                                          np.arange(len(x), dtype=np.uint32)))
        blind = (frames[:, 0, frames.shape[2] // 2:, :] >= MARKING).sum(axis=(1, 2)) == 0
        entry = {"x_mm": x.round(1).tolist(), "y_mm": y.round(1).tolist(), "required_deg_s": need.round(2).tolist(),
                 "blind": blind.tolist(), "blind_share": float(blind.mean()), "checkpoints": {}}
        for ck, (pol, obs_stats) in policies.items():
            mu, _, _ = head.distribution(pol, obs_stats, jnp.asarray(frames))
            steer = np.tanh(np.asarray(mu)[:, 0]) * limit
            err = np.abs(steer - need)
            entry["checkpoints"][ck] = {
                "steer_deg_s": steer.round(2).tolist(),
                "blind_steer_mean_deg_s": float(steer[blind].mean()) if blind.any() else None,
                "blind_abs_error_mean_deg_s": float(err[blind].mean()) if blind.any() else None,
                "sighted_abs_error_mean_deg_s": float(err[~blind].mean()) if (~blind).any() else None}
            c = entry["checkpoints"][ck]
            print(f"{lane:6s} {ck:>8s}: blind views {blind.sum()}/{len(blind)}, steering there {_f(c['blind_steer_mean_deg_s'])} deg/s "
                  f"(|error| {_f(c['blind_abs_error_mean_deg_s'])}); sighted |error| {_f(c['sighted_abs_error_mean_deg_s'])} deg/s", flush=True)
        record["lanes"][lane] = entry
    name = args.name or args.run.resolve().name
    out = prov.write_record(record, prov.results_dir(REPO / "benchmarks" / "results") / f"lane_blind_views_{name}.json")
    _plot(record, out.with_suffix(".png"))
    print(f"written: {out} (+ .png)")
    return 0


def _f(v) -> str:
    return "-" if v is None else f"{v:+.1f}"


def _plot(record: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lanes = record["lanes"]
    fig, axes = plt.subplots(len(lanes), 1, figsize=(11, 3.2 * len(lanes)), squeeze=False)
    for ax, (lane, e) in zip(axes[:, 0], lanes.items()):
        s = np.arange(len(e["blind"]))
        for i in np.flatnonzero(e["blind"]):
            ax.axvspan(i - 0.5, i + 0.5, color="0.85", lw=0)
        ax.plot(s, e["required_deg_s"], "k--", lw=1.2, label="centre line asks")
        for ck, c in e["checkpoints"].items():
            ax.plot(s, c["steer_deg_s"], lw=1, label=f"checkpoint {ck}")
        ax.set_title(f"{lane} lane (grey: blind views, no marking in sight)", fontsize=9)
        ax.set_ylabel("steering deg/s")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("pose along the lane (every stride-th centre-line point)")
    fig.tight_layout()
    fig.savefig(out, dpi=80)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

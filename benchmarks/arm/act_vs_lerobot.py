"""Issue #7, point 2: our ACT (Flax/JAX) vs LeRobot's ACT (lerobot 0.6.1, PyTorch), same demos, same GPU.

    python benchmarks/arm/act_vs_lerobot.py all --config configs/act_arm.yaml --name seed_h100 \\
        [--steps 1000] [--warmup 100] [--window 100] [--holdout 5] [--work /tmp/avl] [key=value ...]

or stage by stage (what `benchmarks/gpu/run.sh act` does, each under its own `timeout`):

    ... demos   --work W      # our generator, timed (frames/s), written as episode folders
    ... ours    --work W      # tasks/arm/job.py's optimiser / learner / jitted train chunk
    ... peer    --work W      # benchmarks/arm/lerobot_peer.py on the same episodes
    ... combine --work W --name NAME   # -> benchmarks/results/act_vs_lerobot_NAME.json

Each stage is its own process, so each side has the whole GPU (JAX preallocates most of the GPU
memory in the process that uses it) and the JAX side never imports torch. Both sides read the
same episode folders with `read_episodes`, hold out the same last `--holdout` episodes, fit the
same normaliser on the rest, run the same number of steps at the same batch size and
learning rate, and time the same way: the first `--warmup` steps untimed (for ours, whole
jitted chunks of `--chunk` steps: compilation), the device synchronised before the clock starts
and stops; a rate per `--window` steps shows the steady state. Replay error is
tasks/arm/evaluate.replay_error (ours) and the same formula on the peer's predictions, on the
held-out episodes and on the first `eval.replay_episodes` training episodes.

Demo throughput: `demos.generate` once (compile included) and, with `--demo-repeat 2`, a second
time compiled (the steady rate); episode writing (JPEG) is timed apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent


def _cfg(args, extra: tuple[str, ...] = ()):
    from mjxlab.config import load_config

    overrides = list(args.overrides) + list(extra)
    if args.batch_size:
        overrides.append(f"train.batch_size={args.batch_size}")
    return load_config(args.config, overrides)


def _write(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1, default=float))
    print(f"wrote {path}", flush=True)


def _jax_prov() -> dict:
    import jax

    from mjxlab.run import provenance as prov

    return {"device": prov.jax_device(), "jax": jax.__version__, "loadavg": prov.loadavg(),
            "command": prov.script_command(repo=ROOT, python=Path(sys.executable).name)}


# ----------------------------------------------------------------------------- stages


def stage_demos(args) -> dict:
    """Our scripted demos at the config's sizes, timed, written as episode folders under WORK/episodes."""
    from mjxlab.tasks.arm import demos as demos_lib

    cfg = _cfg(args)
    d = cfg.demos
    env_cfg = dataclasses.replace(cfg.env, workspace=dataclasses.replace(cfg.env.workspace, distribution=d.distribution))
    expert = demos_lib.ExpertConfig(sag_compensation=d.sag_compensation)
    batch = min(d.batch, d.num_episodes)
    runs = []
    for _ in range(max(1, args.demo_repeat)):
        t0 = time.time()
        out = demos_lib.generate(env_cfg, d.num_episodes, seed=d.seed, batch=batch, expert=expert)  # numpy out: synchronised
        dt = time.time() - t0
        frames = int(out["length"].sum())
        runs.append({"seconds": dt, "frames": frames, "frames_per_s": frames / dt})
        print(f"[demos] {d.num_episodes} episodes, {frames} frames in {dt:.1f} s ({frames / dt:.0f} frames/s)", flush=True)
    scripted_success = float(out["success"].mean())
    if d.only_successful and out["success"].any():
        keep = out["success"] > 0
        out = {k: v[keep] for k, v in out.items()}
    root = Path(args.work) / "episodes"
    if root.exists():
        import shutil

        shutil.rmtree(root)
    t0 = time.time()
    demos_lib.write_episodes(root, out, cfg.env.control_hz)
    write_s = time.time() - t0
    kept = int(out["length"].shape[0])
    info = {**_jax_prov(), "num_episodes": d.num_episodes, "batch": batch, "kept_successful": kept,
            "scripted_success": scripted_success, "frames_kept": int(out["length"].sum()),
            "image": [cfg.env.camera.height, cfg.env.camera.width], "generate": runs,
            "generate_frames_per_s_first": runs[0]["frames_per_s"],
            "generate_frames_per_s_steady": runs[-1]["frames_per_s"] if len(runs) > 1 else None,
            "write_seconds": write_s, "write_frames_per_s": float(out["length"].sum()) / write_s,
            "episodes_dir": str(root)}
    _write(Path(args.work) / "demos.json", info)
    return info


def stage_ours(args) -> dict:
    """Our ACT trained with tasks/arm/job.py's functions on WORK/episodes, timed like the peer."""
    import jax
    import jax.numpy as jnp

    from mjxlab.bc.act import ACT, Normalizer, param_count
    from mjxlab.tasks.arm import demos as demos_lib
    from mjxlab.tasks.arm import evaluate as eval_lib
    from mjxlab.tasks.arm import job

    sys.path.insert(0, str(HERE))
    from lerobot_peer import split_episodes  # noqa: E402  (plain numpy; no torch at import)

    cfg = _cfg(args)
    job.check(cfg)
    steps = args.steps or cfg.train.steps
    chunk = max(1, min(args.chunk, steps))
    n_chunks = -(-steps // chunk)
    steps = n_chunks * chunk
    warm_chunks = min(n_chunks - 1, max(1, -(-args.warmup // chunk))) if n_chunks > 1 else 0
    t0 = time.time()
    data_np = demos_lib.read_episodes(Path(args.work) / "episodes", cfg.model.image_height, cfg.model.image_width)
    read_s = time.time() - t0
    data_np = {k: data_np[k] for k in ("image", "state", "action", "length")}
    train_np, held_np, k = split_episodes(data_np, args.holdout)
    n = int(train_np["length"].shape[0])
    norm = Normalizer.fit_episodes(train_np)
    data = {key: jnp.asarray(v) for key, v in train_np.items()}

    model = ACT(cfg.model)
    tx = job.make_optimizer(cfg.train)
    learner = job.init_learner(cfg, model, tx)
    n_params = param_count(learner.params)
    bn_affine = param_count(_bn_affine(learner.params["backbone"]))
    print(f"[ours] ACT: {n_params / 1e6:.2f}M parameters; {n} train / {k} held-out episodes; {steps} steps "
          f"({n_chunks} chunks of {chunk}, {warm_chunks} warm-up), batch {cfg.train.batch_size}", flush=True)
    run_chunk = job.make_train_chunk(model, tx, cfg.train.batch_size, chunk)
    logs, windows = [], []
    t_start = time.time()
    t_timed = t_mark = None
    mark_step = 0
    for c in range(n_chunks):
        if c == warm_chunks:
            jax.block_until_ready(learner)
            t_timed = t_mark = time.perf_counter()
            mark_step = c * chunk
        learner, metrics = run_chunk(learner, data, norm)
        metrics = {key: float(v) for key, v in metrics.items()}  # a sync, as job.train does per chunk
        step = (c + 1) * chunk
        row = {"step": step, **metrics}
        if c >= warm_chunks and (step - mark_step >= args.window or c + 1 == n_chunks):
            jax.block_until_ready(learner)
            now = time.perf_counter()
            windows.append({"step": step, "steps_per_s": (step - mark_step) / (now - t_mark)})
            t_mark, mark_step = now, step
        logs.append(row)
        if step % args.window < chunk or c + 1 == n_chunks:
            print(f"[ours] step {step}: loss {metrics['loss']:.4f}  l1 {metrics['l1']:.4f}  kl {metrics['kl']:.2e}", flush=True)
    jax.block_until_ready(learner)
    t_end = time.perf_counter()
    timed = steps - warm_chunks * chunk
    variables = {"params": learner.params, "batch_stats": learner.batch_stats}
    replay_train = {key: v[: cfg.eval.replay_episodes] for key, v in train_np.items()}
    replay = {"holdout": eval_lib.replay_error(model, variables, norm, held_np, batch=args.replay_batch) if k else None,
              "train": eval_lib.replay_error(model, variables, norm, replay_train, batch=args.replay_batch)}
    from mjxlab.run import provenance as prov

    out = {**_jax_prov(), "commit": prov.commit(HERE, fallback="uncommitted"), "date": prov.utc_date(), "impl": "mjxlab ACT (Flax)",
           "params": n_params, "bn_affine_params": bn_affine, "params_without_bn_affine": n_params - bn_affine,
           "batch_size": cfg.train.batch_size, "image": [cfg.model.image_height, cfg.model.image_width],
           "data": {"episodes": int(data_np["length"].shape[0]), "train_episodes": n, "holdout_episodes": k,
                    "train_frames": int(train_np["length"].sum()), "holdout_frames": int(held_np["length"].sum()), "read_seconds": read_s},
           "train": {"steps": steps, "chunk_steps": chunk, "warmup_steps": warm_chunks * chunk, "timed_steps": timed,
                     "steps_per_s": timed / (t_end - t_timed) if t_timed else None, "train_seconds": time.time() - t_start,
                     "window_steps_per_s": windows, "log": logs, "final": logs[-1]},
           "replay": replay, "model": dataclasses.asdict(cfg.model), "train_config": dataclasses.asdict(cfg.train)}
    _write(Path(args.work) / "ours.json", out)
    return out


def _bn_affine(backbone: dict) -> dict:
    """The FrozenBatchNorm scale/bias leaves of our backbone params (torchvision's are buffers)."""
    flat = {}

    def walk(node, path):
        for key, v in node.items():
            if isinstance(v, dict) or hasattr(v, "items"):
                walk(v, path + (key,))
            elif key in ("scale", "bias") and any(p.startswith("bn") or p == "downsample_1" for p in path[-1:]):
                flat["/".join(path + (key,))] = v

    walk(backbone, ())
    return flat


def stage_peer(args) -> dict:
    """benchmarks/arm/lerobot_peer.py on the same episodes and settings, in its own process."""
    cmd = [args.peer_python, str(HERE / "lerobot_peer.py"), "--episodes", str(Path(args.work) / "episodes"),
           "--config", args.config, "--steps", str(args.steps), "--warmup", str(args.warmup), "--window", str(args.window),
           "--holdout", str(args.holdout), "--device", args.device, "--kl", args.kl, "--replay-batch", str(args.replay_batch),
           "--out", str(Path(args.work) / "peer.json")]
    if args.batch_size:
        cmd += ["--batch-size", str(args.batch_size)]
    cmd += list(args.overrides)
    print("[peer] " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return json.loads((Path(args.work) / "peer.json").read_text())


def stage_combine(args) -> dict:
    from mjxlab.run import provenance as prov

    work = Path(args.work)
    load = lambda name: json.loads((work / name).read_text()) if (work / name).exists() else None  # noqa: E731
    demos, ours, peer = load("demos.json"), load("ours.json"), load("peer.json")
    out = {"name": args.name, "commit": prov.commit(HERE, fallback="uncommitted"), "date": prov.utc_date(),
           "command": prov.script_command(repo=ROOT, python=Path(sys.executable).name), "config": args.config,
           "overrides": list(args.overrides),
           "settings": {"steps": args.steps, "warmup": args.warmup, "window": args.window, "holdout": args.holdout,
                        "chunk": args.chunk, "kl_mode": args.kl, "batch_size": (ours or peer or {}).get("batch_size")},
           "demos": demos, "ours": ours, "lerobot": peer}
    if ours and peer:
        rs, rp = ours["train"]["steps_per_s"], peer["train"]["steps_per_s"]
        key = "holdout" if ours["replay"]["holdout"] and peer["replay"]["holdout"] else "train"
        eo, ep = ours["replay"][key]["replay_joint_error_deg"], peer["replay"][key]["replay_joint_error_deg"]
        out["summary"] = {
            "device_ours": ours["device"], "device_lerobot": peer["device"],
            "steps_per_s_ours": rs, "steps_per_s_lerobot": rp, "steps_per_s_ratio": rs / rp,
            "params_ours": ours["params"], "params_lerobot": peer["params"],
            "params_lerobot_plus_frozen_bn_affine": peer["params_plus_frozen_bn_affine"],
            "replay_on": key, "replay_joint_error_deg_ours": eo, "replay_joint_error_deg_lerobot": ep,
            "replay_gripper_accuracy_ours": ours["replay"][key]["replay_gripper_accuracy"],
            "replay_gripper_accuracy_lerobot": peer["replay"][key]["replay_gripper_accuracy"],
            "goal_2x_faster": rs >= 2 * rp, "error_ratio_ours_over_lerobot": eo / ep if ep else None,
            # torchvision's ResNet-18 is 64 wide: below that (the quick config) the models differ in size
            "architecture_comparable": ours["model"]["backbone_width"] == 64,
        }
        if demos:
            out["summary"]["demo_frames_per_s"] = demos.get("generate_frames_per_s_steady") or demos["generate_frames_per_s_first"]
        print(json.dumps(out["summary"], indent=1))
    dest = Path(args.results) / f"act_vs_lerobot_{args.name}.json" if not args.out else Path(args.out)
    _write(dest, out)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=("all", "demos", "ours", "peer", "combine"))
    p.add_argument("--config", default="configs/act_arm.yaml")
    p.add_argument("--work", default="/tmp/act_vs_lerobot", help="episodes and per-stage JSONs")
    p.add_argument("--name", default="run", help="-> benchmarks/results/act_vs_lerobot_NAME.json")
    p.add_argument("--results", default=str(os.environ.get("MJXLAB_RESULTS") or ROOT / "benchmarks" / "results"))
    p.add_argument("--out", default="", help="combined JSON path (overrides --results/--name)")
    p.add_argument("--steps", type=int, default=1000, help="optimiser steps for both sides")
    p.add_argument("--batch-size", type=int, default=0, help="0: the config's train.batch_size (8 at the seed's)")
    p.add_argument("--warmup", type=int, default=100, help="untimed steps (ours: rounded up to whole chunks)")
    p.add_argument("--window", type=int, default=100, help="steps per rate window")
    p.add_argument("--chunk", type=int, default=50, help="ours: optimiser steps per jitted lax.scan call")
    p.add_argument("--holdout", type=int, default=5, help="last N episodes held out for the replay error")
    p.add_argument("--demo-repeat", type=int, default=1, help="generate the demos N times (2: also the compiled rate)")
    p.add_argument("--replay-batch", type=int, default=64)
    p.add_argument("--kl", choices=("objective", "value"), default="objective")
    p.add_argument("--device", default="cuda", help="the peer's torch device")
    p.add_argument("--peer-python", default=sys.executable, help="interpreter with torch + lerobot for the peer")
    p.add_argument("overrides", nargs="*", help="config overrides key=value (both sides)")
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_intermixed_args(argv)
    if args.stage != "all":
        {"demos": stage_demos, "ours": stage_ours, "peer": stage_peer, "combine": stage_combine}[args.stage](args)
        return
    base = [sys.executable, str(Path(__file__).resolve())]
    rest = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "all"]
    for stage in ("demos", "ours"):
        subprocess.run(base + [stage] + rest, check=True)
    stage_peer(args)
    stage_combine(args)


if __name__ == "__main__":
    main()

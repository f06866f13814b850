"""An int8 arm policy against its fp32 original: action parity and closed-loop success in the MJX sim HAL.

    python benchmarks/arm/int8_closed_loop.py RUN_DIR --fp32 act.onnx [--int8 act.int8.onnx]
        [--trials-per-zone 20] [--rate 5] [--out benchmarks/results/arm_int8_closed_loop.json]

1. `--int8` missing: quantize `--fp32` with `mjxlab_deploy.arm.quantize`, calibrated on the run's
   recorded episodes (`RUN_DIR/episodes`); its parity report (held-out frames) is kept either way.
2. The same trials for both models: for each zone (center / left / right) `--trials-per-zone`
   tissue placements drawn as `tasks/arm/evaluate.closed_loop` draws them, each with its own
   domain randomisation seed. A trial is the deploy client's loop (`client.run_loop`, the
   `--local` brain: `server.PolicySession` on `ArmPolicy`) driving `MJXArmHAL` (the MJX scene
   behind the Pi's HAL, with the run's camera) for the run's episode length at `--rate`;
   success is the scene's own rule (tissue lifted > 1 cm and held 2 s).
3. Success per model and zone, and the trials where the two models disagree (a paired count:
   identical trials, so any difference is the quantisation's).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from mjxlab.run import provenance as prov

REPO = Path(__file__).resolve().parents[2]
RESULTS = prov.results_dir(REPO / "benchmarks" / "results")


def placements(env_cfg, trials_per_zone: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(zone [T], tissue xy [T, 2]) as `evaluate.closed_loop` draws them."""
    import jax
    import jax.numpy as jnp

    from mjxlab.tasks.arm.env import ZONES, sample_in_zone

    keys = jax.random.split(jax.random.PRNGKey(seed), len(ZONES) * trials_per_zone)
    zone = np.repeat(np.arange(len(ZONES)), trials_per_zone)
    xy = jax.vmap(lambda k, z: sample_in_zone(k, env_cfg.workspace, z))(keys, jnp.asarray(zone))
    return zone, np.asarray(xy)


def run_trials(model: Path, hal, rate: float, zone: np.ndarray, xy: np.ndarray, seed: int) -> list[dict]:
    """Each trial on `hal` (an `MJXArmHAL`, reset per trial: one compile serves every model)."""
    from mjxlab_deploy.arm.client import ClientConfig, LocalBrain, run_loop
    from mjxlab_deploy.arm.policy_runner import ArmPolicy
    from mjxlab_deploy.arm.server import PolicySession

    policy = ArmPolicy(str(model), threads=1)
    frames = int(round(hal.env.cfg.episode_seconds * rate))
    out = []
    for i, (z, place) in enumerate(zip(zone, xy)):
        hal.reset(seed + i, place)
        result = run_loop(hal, LocalBrain(PolicySession(policy)), ClientConfig(rate_hz=rate, frames=frames, realtime=False))
        metrics = hal.metrics()
        out.append({"zone": int(z), "placement": [round(float(v), 4) for v in place], "frames": result.frames,
                    "success": bool(metrics["success"] > 0.5), "max_lifted_s": round(metrics["max_lifted_s"], 2)})
    return out


def summary(trials: list[dict]) -> dict:
    from mjxlab.tasks.arm.env import ZONES

    ok = np.array([t["success"] for t in trials])
    zone = np.array([t["zone"] for t in trials])
    return {"success": float(ok.mean()), "successes": int(ok.sum()), "trials": len(trials),
            "by_zone": {name: float(ok[zone == j].mean()) for j, name in enumerate(ZONES)}}


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="the training run (its config, and its episodes to calibrate on)")
    p.add_argument("--fp32", required=True, help="the run's fp32 export (mjxlab export)")
    p.add_argument("--int8", help="an int8 model of it (default: quantize --fp32 now, beside it)")
    p.add_argument("--trials-per-zone", type=int, default=20)
    p.add_argument("--rate", type=float, default=5.0, help="control rate (the seed's 5 Hz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(RESULTS / "arm_int8_closed_loop.json"))
    args = p.parse_args(argv[1:])

    import logging

    import onnxruntime as ort

    logging.getLogger("mjxlab_deploy.arm.client").setLevel(logging.ERROR)  # one rate warning per trial otherwise

    from mjxlab.run.rundir import RunDir
    from mjxlab_deploy.arm import quantize

    run = RunDir(Path(args.run))
    cfg = run.load_config()
    env_cfg = dataclasses.replace(cfg.env, control_hz=args.rate)
    fp32 = Path(args.fp32)
    int8 = Path(args.int8) if args.int8 else fp32.with_name(fp32.stem + ".int8.onnx")
    if not args.int8:
        quantize.quantize(fp32, run.path / "episodes", int8)
    parity = json.loads(int8.with_suffix(".parity.json").read_text())
    export_path = fp32.with_suffix(".parity.json")  # mjxlab export's report, beside the model
    export_report = json.loads(export_path.read_text()) if export_path.exists() else {}
    doc = {
        **prov.record_header(argv, REPO, f"{prov.cpu_device()}, onnxruntime {ort.__version__} CPU"),
        "run": str(run.path),
        "model": {"params": export_report.get("params"), "image": [cfg.model.image_height, cfg.model.image_width],
                  "chunk_size": cfg.model.chunk_size},
        "rate_hz": args.rate,
        "episode_frames": int(round(env_cfg.episode_seconds * args.rate)),
        "parity": {k: v for k, v in parity.items() if k not in ("model", "fp32_model")},
    }
    from mjxlab.tasks.arm.sim_hal import MJXArmHAL

    zone, xy = placements(env_cfg, args.trials_per_zone, args.seed)
    hal = MJXArmHAL(env_cfg, rate_hz=args.rate, seed=args.seed, placement=xy[0])
    hal.capture_jpeg()  # compiles the camera outside the timings
    trials = {}
    for name, model in (("fp32", fp32), ("int8", int8)):
        t0 = time.perf_counter()
        trials[name] = run_trials(model, hal, args.rate, zone, xy, args.seed)
        doc[name] = {"model": str(model), "seconds": round(time.perf_counter() - t0, 1), **summary(trials[name])}
        print(f"{name}: {json.dumps(doc[name])}", flush=True)
    differ = [i for i, (a, b) in enumerate(zip(trials["fp32"], trials["int8"])) if a["success"] != b["success"]]
    doc["paired"] = {"trials": len(zone), "outcomes_differ": len(differ),
                     "fp32_only": sum(trials["fp32"][i]["success"] for i in differ),
                     "int8_only": sum(trials["int8"][i]["success"] for i in differ)}
    doc["trials"] = [{"zone": a["zone"], "placement": a["placement"], "fp32": a["success"], "int8": b["success"],
                      "fp32_max_lifted_s": a["max_lifted_s"], "int8_max_lifted_s": b["max_lifted_s"]}
                     for a, b in zip(trials["fp32"], trials["int8"])]
    print(json.dumps(doc["paired"]))
    prov.write_record(doc, args.out)
    return doc


if __name__ == "__main__":
    main()

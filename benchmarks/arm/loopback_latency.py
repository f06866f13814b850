"""Seed 001's loop on loopback on this machine: per-frame latency breakdown and achieved control rate.

    python benchmarks/arm/loopback_latency.py [--resolution 480x640 --resolution 240x320]
        [--frames 100] [--rate 5] [--hal replay|mjx] [--onnx MODEL.onnx] [--threads 1 --threads 2]
        [--int8] [--reuse-models]

For each resolution (and each server thread count):

1. Camera frames of the MJX arm scene rendered at that resolution (`mjxlab.tasks.arm.sim_hal`),
   driven along a reach from home: realistic frames (table, arm, tissue, camera noise), so JPEG
   sizes and decode times are those of a noisy 640x480 camera, not of a flat test pattern.
2. The seed-size ACT (ResNet-18, d 256, 4+4+1 layers, chunk 50; 18.7M parameters), random init,
   exported through `mjxlab.export.act.export_policy` (the code path of `mjxlab export`, contract
   checks and parity report included). `--onnx` skips this and uses the given model instead.
3. `mjxlab-arm-server MODEL.onnx` (onnxruntime, CPU) and `mjxlab-arm-client` as two processes on
   127.0.0.1, the client at `--rate` Hz for `--frames` frames with its telemetry CSV. The client's
   watchdog is relaxed (reply timeout 5 s, home after 30 s) so that a loop slower than the rate
   is measured for all its frames instead of being sent home after the first late replies.
   `--hal replay` (default): a kinematic arm whose camera JPEG-encodes the frames of step 1 in
   turn, so capture costs what a camera's JPEG encode costs and the figures are about the loop.
   `--hal mjx`: the MJX sim HAL itself, whose capture is a ray-cast render of the scene on the
   CPU (it competes with the server for the two cores: figures about the sim as much as the loop).
4. p50/p99 of every telemetry stage (frame 0, which opens the connection, left out), the achieved
   rate and the loop period (p50/p99/max of the gaps between frame starts) from the wall-clock stamps,
   the load average before and after: the machine is shared.

`--int8` also runs every loop with an int8 model of the same ACT (`mjxlab_deploy.arm.quantize`:
batch norm folded into the convolutions, static QDQ int8 convolutions), calibrated on
`--calibration-frames` rendered frames of the reach, written as episodes; its parity report
(fp32 vs int8 actions on frames held out of the calibration) goes into the record. With the
random-init seed model that parity says how the arithmetic differs, not how a trained policy
behaves: `benchmarks/arm/int8_closed_loop.py` judges that (parity and closed-loop success in the
MJX sim HAL) on a trained run.
"""

from __future__ import annotations

import argparse
import io
import itertools
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mjxlab.run import provenance as prov
from mjxlab.run.provenance import loadavg

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
RESULTS = prov.results_dir(REPO / "benchmarks" / "results")
STAGES = ("capture_ms", "encode_ms", "send_ms", "transfer_ms", "decode_ms", "inference_ms", "ensemble_ms",
          "reply_ms", "actuation_ms", "total_ms")
REACH_DEG = np.array([100.0, 120.0, 135.0, 115.0, 125.0])  # where the rendered frames' reach goes
REPLY_TIMEOUT_S, HOME_TIMEOUT_S = 5.0, 30.0  # client watchdog, relaxed: measure slow loops, do not stop them


# ----- the replay camera arm (imported by the client process: numpy + pillow only) ------------
def replay_arm(frames: str, jpeg_quality: int = 85):
    """`--sim-factory loopback_latency:replay_arm --sim-option frames=FILE.npz`: `EchoArmHAL`'s
    kinematics with a camera that JPEG-encodes the recorded uint8 frames [K, H, W, 3] in turn."""
    from PIL import Image

    from mjxlab_deploy.arm.hal import EchoArmHAL

    with np.load(frames) as f:
        images = f["frames"]
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"{frames}: 'frames' must be uint8 [K, H, W, 3], got {images.dtype} {list(images.shape)}")

    class ReplayCameraArm(EchoArmHAL):
        def __init__(self) -> None:
            super().__init__(image_size=images.shape[1:3], jpeg_quality=jpeg_quality)
            self.shown = 0

        def capture_jpeg(self) -> bytes:
            buf = io.BytesIO()
            Image.fromarray(images[self.shown % len(images)]).save(buf, format="JPEG", quality=self.jpeg_quality)
            self.shown += 1
            return buf.getvalue()

    return ReplayCameraArm()


# ----- frames and model --------------------------------------------------------------------------
def render_frames(height: int, width: int, count: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """`count` frames uint8 [K, H, W, 3] of the MJX arm reaching from home, and the states they show."""
    from mjxlab.tasks.arm.sim_hal import make

    arm = make(height=height, width=width, rate_hz=rate_hz, seed=0)
    frames, states = [], []
    for k in range(count):
        states.append(arm.joint_state())
        frames.append(arm.capture_rgb())
        arm.set_joints(90.0 + (REACH_DEG - 90.0) * (k + 1) / count)
        arm.step(1.0 / rate_hz)
    return np.stack(frames), np.stack(states).astype(np.float32)


def export_seed_model(height: int, width: int, frames: np.ndarray, states: np.ndarray, out: Path) -> dict:
    """The seed-size ACT at this image size, random init, through the exporter; its parity report.
    Parity observations: the frames JPEG-encoded and decoded as the server decodes them."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from PIL import Image

    from mjxlab.bc.act import ACT, ACTConfig, Normalizer, init_variables
    from mjxlab.export import act as act_export
    from mjxlab.tasks.arm import job
    from mjxlab_deploy.arm.policy_runner import decode_jpeg

    base = job.Config()
    cfg = dataclasses.replace(base, model=ACTConfig(image_height=height, image_width=width),
                              env=dataclasses.replace(base.env, camera=dataclasses.replace(base.env.camera, height=height, width=width)))
    model = ACT(cfg.model)
    t = time.perf_counter()
    variables = init_variables(model, jax.random.PRNGKey(0))
    init_s = time.perf_counter() - t
    deg = lambda v: jnp.full((5,), v, jnp.float32)  # noqa: E731
    norm = Normalizer(deg(90.0), deg(20.0), deg(90.0), deg(20.0))  # plausible; latency does not depend on it

    def pi_decoded(img: np.ndarray) -> np.ndarray:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=85)
        return decode_jpeg(buf.getvalue(), height, width)

    images = np.stack([pi_decoded(f) for f in frames])
    report = act_export.export_policy(cfg, model, variables, norm, out, images, states, batch=2)
    return {"init_seconds": round(init_s, 1), **{k: report[k] for k in (
        "params", "params_in_graph", "model_bytes", "convert_seconds", "observations", "max_abs_diff_actions_deg", "fp32_parity_ok",
        "latency_fp32_1thread")}}


# ----- the loop ------------------------------------------------------------------------------------
def start_server(model: Path, threads: int | None, log: Path) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "mjxlab_deploy.arm.server", str(model), "--port", "0", "--log-level", "WARNING"]
    if threads:
        cmd += ["--threads", str(threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)
    line = proc.stdout.readline()  # the server prints "listening on HOST:PORT" once the model is loaded and warm
    match = re.search(r"listening on [\d.]+:(\d+)", line)
    if not match:
        proc.kill()
        raise RuntimeError(f"server did not start: {line!r}; see {log}")
    return proc, int(match.group(1))


def run_client(port: int, hal: str, frames_file: Path, size: tuple[int, int], rate: float, frames: int, csv: Path,
               log: Path) -> tuple[list[str], int]:
    if hal == "replay":
        factory = ["--sim-factory", "loopback_latency:replay_arm", "--sim-option", f"frames={frames_file}"]
    else:
        factory = ["--sim-factory", "mjxlab.tasks.arm.sim_hal:make", "--sim-option", f"height={size[0]}",
                   "--sim-option", f"width={size[1]}", "--sim-option", f"rate_hz={rate}"]
    cmd = [sys.executable, "-m", "mjxlab_deploy.arm.client", "--server", f"127.0.0.1:{port}", "--hal", "sim", *factory,
           "--rate", str(rate), "--frames", str(frames), "--telemetry", str(csv), "--log-level", "WARNING",
           "--reply-timeout", str(REPLY_TIMEOUT_S), "--home-timeout", str(HOME_TIMEOUT_S)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(cmd, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT, check=False)
    return cmd, done.returncode


def summarize(csv: Path, rate: float, skip: int = 1) -> dict:
    from mjxlab_deploy.arm.telemetry import achieved_rate_hz, read_rows, summarize as stage_summary

    rows = read_rows(csv)
    kept = rows[skip:]
    period_ms = 1e3 / rate
    totals = np.array([float(r["total_ms"]) for r in kept if r["status"] == "ok"])
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    achieved = achieved_rate_hz(kept)
    # frame k started at its stamp (written when it ended) less its capture-to-actuation time
    starts = np.array([float(r["wall_time"]) - float(r["total_ms"]) / 1e3 for r in kept])
    gaps_ms = np.diff(starts) * 1e3
    stages = {k.removesuffix("_ms"): {"p50_ms": round(v["p50"], 2), "p99_ms": round(v["p99"], 2), "mean_ms": round(v["mean"], 2)}
              for k, v in stage_summary(kept).items()}
    return {
        "frames": len(rows),
        "frames_summarized": len(kept),
        "statuses": statuses,
        "achieved_rate_hz": round(achieved, 3),
        "target_rate_hz": rate,
        "holds_target_rate": bool(achieved >= 0.99 * rate and statuses.get("ok", 0) == len(rows)),
        "frames_within_period": float(np.mean(totals <= period_ms)) if totals.size else 0.0,
        "loop_period_ms": {"p50": round(float(np.percentile(gaps_ms, 50)), 2), "p99": round(float(np.percentile(gaps_ms, 99)), 2),
                           "max": round(float(gaps_ms.max()), 2)},
        "breakdown": stages,
    }


def jpeg_sizes(frames: np.ndarray, quality: int = 85) -> dict:
    from PIL import Image

    sizes = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="JPEG", quality=quality)
        sizes.append(len(buf.getvalue()))
    return {"mean_bytes": int(np.mean(sizes)), "min_bytes": int(min(sizes)), "max_bytes": int(max(sizes)), "quality": quality}


def int8_model(fp32: Path, tag: str, size: tuple[int, int], args: argparse.Namespace, workdir: Path) -> tuple[Path, dict]:
    """`fp32` quantized to int8, calibrated on rendered frames of the reach written as episodes
    (or, with `--reuse-models`, the one an earlier run left in `workdir`); its parity report."""
    import shutil

    from PIL import Image

    from mjxlab_deploy.arm import quantize
    from mjxlab_deploy.arm.episodes import EpisodeWriter

    out = fp32.with_name(fp32.stem + ".int8.onnx")
    report = out.with_suffix(".parity.json")
    if not (args.reuse_models and out.exists() and report.exists()):
        print(f"[{tag}] rendering {args.calibration_frames} calibration frames and quantizing to int8", flush=True)
        frames, states = render_frames(*size, args.calibration_frames, args.rate)
        episodes = workdir / f"calibration_{tag}"
        if episodes.exists():
            shutil.rmtree(episodes)
        writer = EpisodeWriter(episodes, fps=args.rate, source="sim")
        writer.begin()
        for k, (frame, state) in enumerate(zip(frames, states)):
            buf = io.BytesIO()
            Image.fromarray(frame).save(buf, format="JPEG", quality=85)
            writer.add(buf.getvalue(), state, state, k / args.rate)
        writer.end()
        quantize.quantize(fp32, episodes, out, calibration_frames=args.calibration_frames * 3 // 4)
    parity = json.loads(report.read_text())
    keep = ("model_bytes", "quantization", "frames", "max_abs_diff_deg", "p99_abs_diff_deg", "mean_abs_diff_deg",
            "first_step_max_abs_diff_deg", "actions_range_deg")
    return out, {"path": str(out), "source": f"int8 of {fp32.name}", "parity_vs_fp32": {k: parity.get(k) for k in keep}}


def seed_model(tag: str, size: tuple[int, int], frames: np.ndarray, states: np.ndarray, workdir: Path, reuse: bool) -> tuple[Path, dict]:
    """The seed-size ACT at this resolution: exported now, or (`--reuse-models`) the one an earlier
    run of this script exported into `workdir`, with that export's own parity report."""
    model = workdir / f"act_seed_{tag}.onnx"
    source = "seed-size ACTConfig(), random init (latency does not depend on the weights)"
    report = model.with_suffix(".parity.json")
    if reuse and model.exists() and report.exists():
        parity = json.loads(report.read_text())
        keep = ("params", "params_in_graph", "model_bytes", "convert_seconds", "observations", "max_abs_diff_actions_deg",
                "fp32_parity_ok", "latency_fp32_1thread")
        return model, {"path": str(model), "source": source + "; reused from an earlier export into --workdir",
                       **{k: parity.get(k) for k in keep}}
    print(f"[{tag}] exporting the seed-size ACT (random init)", flush=True)
    return model, {"path": str(model), "source": source, **export_seed_model(*size, frames[:4], states[:4], model)}


def one_resolution(size: tuple[int, int], args: argparse.Namespace, workdir: Path) -> list[dict]:
    h, w = size
    tag = f"{h}x{w}"
    print(f"[{tag}] rendering {args.camera_frames} MJX frames", flush=True)
    frames, states = render_frames(h, w, args.camera_frames, args.rate)
    frames_file = workdir / f"frames_{tag}.npz"
    np.savez(frames_file, frames=frames)
    if args.onnx:
        model, model_info = Path(args.onnx), {"path": args.onnx, "source": "--onnx"}
    else:
        model, model_info = seed_model(tag, size, frames, states, workdir, args.reuse_models)
    print(f"[{tag}] {json.dumps(model_info)}", flush=True)
    models = [("fp32", model, model_info)]
    if args.int8:
        q_model, q_info = int8_model(model, tag, size, args, workdir)
        print(f"[{tag}] {json.dumps(q_info)}", flush=True)
        models.append(("int8", q_model, q_info))
    results = []
    for (precision, model, model_info), threads in itertools.product(models, args.threads or [None]):
        label = f"{tag}_{args.hal}_{precision}_t{threads or 'default'}"
        result: dict = {"resolution": tag, "hal": args.hal, "precision": precision, "server_threads": threads or "onnxruntime default",
                        "camera_jpeg": jpeg_sizes(frames), "model": model_info, "loadavg_before": loadavg()}
        server, port = start_server(model, threads, workdir / f"server_{label}.log")
        try:
            print(f"[{label}] server on port {port}; client at {args.rate} Hz for {args.frames} frames", flush=True)
            csv = workdir / f"telemetry_{label}.csv"
            cmd, rc = run_client(port, args.hal, frames_file, size, args.rate, args.frames, csv, workdir / f"client_{label}.log")
        finally:
            server.terminate()
            server.wait(10)
        result["loadavg_after"] = loadavg()
        result["client_command"] = " ".join(Path(c).name if c == sys.executable else c for c in cmd)
        result["client_exit_code"] = rc
        result["telemetry_csv"] = str(csv)
        result.update(summarize(csv, args.rate))
        print(json.dumps({k: v for k, v in result.items() if k != "model"}, indent=1), flush=True)
        results.append(result)
    return results


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH like 480x640, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=parse_size, action="append", help="HxW, repeatable (default 480x640)")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--rate", type=float, default=5.0)
    p.add_argument("--hal", choices=("replay", "mjx"), default="replay")
    p.add_argument("--onnx", help="use this exported model instead of exporting the seed-size one (one resolution: its own)")
    p.add_argument("--threads", type=int, action="append", help="server onnxruntime intra-op threads, repeatable (default: onnxruntime's)")
    p.add_argument("--int8", action="store_true", help="also run each loop with an int8 model of the same ACT")
    p.add_argument("--calibration-frames", type=int, default=40, help="--int8: rendered frames (3/4 calibrate, 1/4 check parity)")
    p.add_argument("--reuse-models", action="store_true", help="use the seed-size exports an earlier run left in --workdir")
    p.add_argument("--camera-frames", type=int, default=8, help="distinct rendered frames the replay camera cycles through")
    p.add_argument("--workdir", default="/tmp/arm_loopback_latency")
    p.add_argument("--out", default=str(RESULTS / "arm_loopback_latency.json"))
    args = p.parse_args(argv[1:])
    sizes = args.resolution or [(480, 640)]
    if args.onnx:
        import onnx

        meta = {q.key: q.value for q in onnx.load(args.onnx, load_external_data=False).metadata_props}
        sizes = [(int(meta["image_height"]), int(meta["image_width"]))]
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    import onnxruntime as ort

    device = f"{prov.cpu_device()}, onnxruntime {ort.__version__} CPU; server and client on the same cores"
    doc = {**prov.record_header(argv, REPO, device),
           "note": "frame 0 (connection set-up) is left out of the breakdown; stages as in mjxlab_deploy/arm/README.md (telemetry)",
           "client_watchdog": {"reply_timeout_s": REPLY_TIMEOUT_S, "home_timeout_s": HOME_TIMEOUT_S},
           "runs": []}
    for size in sizes:
        doc["runs"] += one_resolution(size, args, workdir)
    prov.write_record(doc, args.out)
    return doc


if __name__ == "__main__":
    main()

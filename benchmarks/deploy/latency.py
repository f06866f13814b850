"""EyeBot deploy latency on this machine, onnxruntime on one thread as the proxy for the Pi.

    python benchmarks/deploy/latency.py [--runs 3000] [--periods 650] [--rt-priority 50]

1. Export the seed network (the default `NetworkConfig()`: convs 16-32-64, MLP 256-64, at
   120x160, no pooling) untrained, through the export's own conversion and contract checks, and
   its static int8 (QDQ) version calibrated on simulator frames.
2. Inference latency of one frame, p50/p99, fp32 and int8, `mjxlab_deploy.onnx_model.load_session`
   with one intra-op thread (the runtime's own settings), in alternating blocks so that changing
   background load hits both alike; once under normal scheduling, once under SCHED_FIFO.
3. Control-period jitter of the fixed-rate 10 Hz loop: `mjxlab-eyebot --hal fake` (the real
   runner, wall clock, synthetic camera) for >= 600 periods, from its telemetry, without and with
   `--rt-priority`.
4. FLOPs of the seed network from the ONNX graph, and the Pi 4 (Cortex-A72) latency they imply
   at an assumed sustained single-core throughput (an assumption, stated in the output).

The machine may be shared: the load average is recorded beside every figure.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mjxlab.run import provenance as prov
from mjxlab.run.provenance import loadavg

REPO = Path(__file__).resolve().parents[2]
RESULTS = prov.results_dir(REPO / "benchmarks" / "results")

# Pi 4 assumption: sustained fp32 GFLOP/s of onnxruntime (MLAS) on ONE Cortex-A72 core at 1.5 GHz
# for these small convolutions. Anchor: HPL on a Pi 4 with a 64-bit OS measures ~8 GFLOP/s fp64
# on 4 cores (Feiereisen 2022, https://feiereisen.net/?page_id=924), i.e. ~2 GFLOP/s fp64 per
# core; NEON fits twice the fp32 lanes (~4 GFLOP/s per core for large GEMM), and small convs
# with im2col reach less. Assumed 3 GFLOP/s, bracketed 2 to 5.
PI4_GFLOPS_ASSUMED, PI4_GFLOPS_RANGE = 3.0, (2.0, 5.0)
PI4_INT8_SPEEDUP_ASSUMED = 1.5  # ARMv8.0 (no SDOT): widening int8 multiplies, ~1.5x over fp32 at best
PI4_DRAM_GB_S_ASSUMED = 4.0  # sustained read bandwidth (LPDDR4-3200, 32-bit bus): an assumption


# ----- provenance ------------------------------------------------------------------------------
def provenance(argv: list[str]) -> dict:
    return {
        "device": f"{prov.cpu_device()}, onnxruntime CPU, 1 thread",
        "date": prov.utc_date(),
        "commit": prov.commit(REPO, dirty=True, fallback=""),
        "command": prov.script_command(argv, REPO),
    }


# ----- the seed network, exported --------------------------------------------------------------
def sim_frames(count: int) -> np.ndarray:
    """Camera frames float32 [n,1,120,160] from the lane simulator, weaving from every spawn."""
    from mjxlab.tasks.lane_keeping.track import DEFAULT_TRACK
    from mjxlab_deploy.lanesim import LaneSim

    sim = LaneSim.from_track_file(DEFAULT_TRACK)
    per_spawn = math.ceil(count / len(sim.spawns))
    frames = []
    for spawn in range(len(sim.spawns)):
        sim.reset(spawn)
        for k in range(per_spawn):
            frames.append(sim.gray_frame())
            sim.set_speed(150, int(30 * math.sin(k / 4)))
            sim.advance(100)
    return (np.stack(frames)[:count, None].astype(np.float32) / 255.0).astype(np.float32)


def export_seed_network(workdir: Path, calibration: np.ndarray) -> dict:
    """fp32 and int8 ONNX of the untrained default network, checked like `mjxlab export`."""
    import jax
    import jax.numpy as jnp
    import onnx

    from mjxlab.export import lane
    from mjxlab.rl.ppo import RunningStats
    from mjxlab.tasks.lane_keeping import job

    cfg = job.Config()  # default NetworkConfig(), 160x120 camera
    params = job.build_network(cfg).init(jax.random.PRNGKey(0), jnp.zeros((1, 1, 120, 160)))
    fn = lane.policy_function(cfg, params, RunningStats.create())
    fp32 = workdir / "seed_net.onnx"
    t = time.perf_counter()
    lane.write_checked(lane.add_metadata(lane.convert(fn, 17), lane.metadata(cfg, RunningStats.create())), fp32, 17)
    convert_s = time.perf_counter() - t
    int8 = lane.quantize_int8(fp32, workdir / "seed_net.int8.onnx", calibration)
    lane.write_checked(onnx.load(str(int8)), int8, 17)
    jax_mu = np.asarray(jax.jit(fn)(calibration[:64])[0])
    return {"cfg": cfg, "fp32": fp32, "int8": int8, "jax_mu": jax_mu, "convert_s": convert_s}


# ----- FLOPs -------------------------------------------------------------------------------------
def count_flops(path: Path) -> dict:
    """Multiply-adds of Conv, Gemm and MatMul for one frame (batch 1), from inferred shapes."""
    import onnx
    from onnx import numpy_helper, shape_inference

    model = onnx.load(str(path))
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 1
    model = shape_inference.infer_shapes(model)
    shapes = {}
    for v in [*model.graph.input, *model.graph.value_info, *model.graph.output]:
        dims = v.type.tensor_type.shape.dim
        shapes[v.name] = tuple(d.dim_value if d.HasField("dim_value") else 1 for d in dims)
    inits = {i.name: numpy_helper.to_array(i).shape for i in model.graph.initializer}
    shape = lambda n: inits.get(n) or shapes.get(n)  # noqa: E731
    layers, params = [], int(sum(np.prod(s) for s in inits.values()))
    for node in model.graph.node:
        if node.op_type == "Conv":
            w, y = shape(node.input[1]), shape(node.output[0])
            macs = int(np.prod(y)) * int(np.prod(w[1:]))
            layers.append({"op": "Conv", "weight": list(w), "out": list(y), "macs": macs})
        elif node.op_type in ("Gemm", "MatMul"):
            a, b = shape(node.input[0]), shape(node.input[1])
            trans_b = any(att.name == "transB" and att.i for att in node.attribute)
            k, n = (b[1], b[0]) if trans_b else (b[-2], b[-1])
            macs = int(np.prod(a[:-1])) * k * n
            layers.append({"op": node.op_type, "weight": list(b), "macs": int(macs)})
    macs = sum(layer["macs"] for layer in layers)
    return {"macs": macs, "flops": 2 * macs, "params": params, "layers": layers}


# ----- inference latency -------------------------------------------------------------------------
def set_fifo(priority: int) -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO if priority > 0 else os.SCHED_OTHER, os.sched_param(max(priority, 0)))
        return True
    except (AttributeError, OSError):
        return False


def stats_ms(times_ms: list[float]) -> dict:
    a = np.asarray(times_ms)
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "max_ms": float(a.max())}


def inference_latency(models: dict[str, Path], frames: np.ndarray, runs: int, block: int = 250, rewarm: int = 20) -> dict:
    """Single-frame `session.run` times per model, interleaved in blocks, one intra-op thread.

    Interleaving makes changing background load hit every model alike; `rewarm` untimed runs
    after each switch keep the other model's eviction of the caches out of the figures."""
    from mjxlab_deploy.onnx_model import load_session

    sessions = {name: load_session(path, threads=1) for name, path in models.items()}
    times: dict[str, list[float]] = {name: [] for name in models}
    for s in sessions.values():  # warm-up: allocations, kernel selection
        for i in range(50):
            s.run(None, {"obs": frames[i % len(frames)][None]})
    load_before = loadavg()
    for start in range(0, runs, block):
        for name, s in sessions.items():
            for i in range(rewarm):  # untimed: the robot runs one model, never a switch from another
                s.run(None, {"obs": frames[i % len(frames)][None]})
            for i in range(start, min(start + block, runs)):
                x = frames[i % len(frames)][None]
                t = time.perf_counter_ns()
                s.run(None, {"obs": x})
                times[name].append((time.perf_counter_ns() - t) / 1e6)
    return {"loadavg_before": load_before, "loadavg_after": loadavg(),
            **{name: stats_ms(t) for name, t in times.items()}}


# ----- control-period jitter -------------------------------------------------------------------------
def runner_command() -> list[str]:
    script = Path(sys.executable).parent / "mjxlab-eyebot"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "mjxlab_deploy.eyebot.runner"]


def loop_jitter(model: Path, periods: int, rt_priority: int, workdir: Path) -> dict:
    """`mjxlab-eyebot --hal fake` at the model's 100 ms period; jitter = cycle start - deadline."""
    tel = workdir / f"jitter_rt{rt_priority}.csv"
    cmd = [*runner_command(), "--hal", "fake", "--onnx", str(model), "--mode", "eval", "--episodes", "1",
           "--max-steps", str(periods + 1), "--telemetry", str(tel), "--no-lcd-frames"]
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority)]
    load_before = loadavg()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=periods * 0.1 + 120)
    with tel.open() as f:
        rows = list(csv.DictReader(f))[1:]  # cycle 0 defines the grid (jitter 0 by construction)
    jitter = np.asarray([float(r["jitter_ms"]) for r in rows])
    period = np.asarray([float(r["period_ms"]) for r in rows])
    work = np.asarray([float(r["work_ms"]) for r in rows])
    infer = np.asarray([float(r["inference_ms"]) for r in rows])
    sched = [line for line in proc.stderr.splitlines() if "SCHED" in line or "scheduling" in line]
    return {
        "command": " ".join(["mjxlab-eyebot", *cmd[len(runner_command()):]]),
        "returncode": proc.returncode,
        "scheduling": sched[0].split("] ", 1)[-1] if sched else "normal scheduling",
        "periods": int(len(rows)),
        "abs_jitter_p50_ms": float(np.percentile(np.abs(jitter), 50)),
        "abs_jitter_p99_ms": float(np.percentile(np.abs(jitter), 99)),
        "abs_jitter_max_ms": float(np.abs(jitter).max()),
        "period_p1_p99_ms": [float(np.percentile(period, 1)), float(np.percentile(period, 99))],
        "overruns": int(sum(int(r["overrun"]) > 0 for r in rows)),
        "work_p50_p99_ms": [float(np.percentile(work, 50)), float(np.percentile(work, 99))],
        "inference_in_loop_p50_p99_ms": [float(np.percentile(infer, 50)), float(np.percentile(infer, 99))],
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
    }


# ----- main ----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3000, help="timed inferences per model and scheduling")
    ap.add_argument("--periods", type=int, default=650, help="control periods per jitter run (>= 600)")
    ap.add_argument("--rt-priority", type=int, default=50, help="SCHED_FIFO priority for the rt runs (0: skip)")
    ap.add_argument("--out", type=Path, default=RESULTS / "deploy_latency.json")
    ap.add_argument("--workdir", type=Path, default=None, help="where the models and telemetry go (default: a temp dir)")
    args = ap.parse_args(argv[1:])
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="deploy_latency_"))
    workdir.mkdir(parents=True, exist_ok=True)

    doc = provenance(argv)
    doc["loadavg_start"] = loadavg()
    frames = sim_frames(240)
    seed = export_seed_network(workdir, frames)
    from mjxlab_deploy.onnx_model import load_session

    onnx_mu = load_session(seed["fp32"]).run(["mu_u"], {"obs": frames[:64]})[0]
    models = {"fp32": seed["fp32"], "int8": seed["int8"]}
    flops = count_flops(seed["fp32"])
    net = seed["cfg"].network
    doc["network"] = {
        "config": "NetworkConfig() default (seed 004): conv 16@5x5/2, 32@5x5/2, 64@3x3/2 (ReLU), dense 256-64 (tanh), mu and value heads",
        "conv_features": list(net.conv_features), "conv_kernels": list(net.conv_kernels),
        "conv_strides": list(net.conv_strides), "hidden": list(net.hidden), "input": [1, 1, 120, 160],
        "weights": "untrained (latency does not depend on the values)",
        "parity_max_abs_diff_mu_u_fp32": float(np.max(np.abs(seed["jax_mu"] - onnx_mu))),
        "model_bytes": {k: p.stat().st_size for k, p in models.items()},
        **flops,
    }
    doc["inference_1thread"] = {"normal": inference_latency(models, frames, args.runs)}
    if args.rt_priority and set_fifo(args.rt_priority):
        try:
            doc["inference_1thread"][f"sched_fifo_{args.rt_priority}"] = inference_latency(models, frames, args.runs)
        finally:
            set_fifo(0)
    normal = doc["inference_1thread"]["normal"]
    doc["inference_1thread"]["int8_speedup_p50"] = normal["fp32"]["p50_ms"] / normal["int8"]["p50_ms"]
    doc["inference_1thread"]["goal_fp32_p99_le_2ms"] = bool(normal["fp32"]["p99_ms"] <= 2.0)

    doc["control_loop_10hz"] = {"normal": loop_jitter(seed["fp32"], args.periods, 0, workdir)}
    if args.rt_priority:
        doc["control_loop_10hz"][f"rt_priority_{args.rt_priority}"] = loop_jitter(seed["fp32"], args.periods, args.rt_priority, workdir)
    doc["control_loop_10hz"]["goal_abs_jitter_p99_le_2ms"] = {
        k: bool(v["abs_jitter_p99_ms"] <= 2.0) for k, v in doc["control_loop_10hz"].items() if isinstance(v, dict)}

    gflop = flops["flops"] / 1e9
    x86_gflops = gflop / (normal["fp32"]["p50_ms"] / 1e3)
    pi_ms = 1e3 * gflop / PI4_GFLOPS_ASSUMED
    fc_mb = 4 * max(int(np.prod(layer["weight"])) for layer in flops["layers"] if layer["op"] != "Conv") / 1e6
    doc["pi4_estimate"] = {
        "assumption": (f"onnxruntime fp32 on ONE Cortex-A72 core (Pi 4, 1.5 GHz) sustains {PI4_GFLOPS_ASSUMED:g} GFLOP/s "
                       f"on these convolutions (range {PI4_GFLOPS_RANGE[0]:g}-{PI4_GFLOPS_RANGE[1]:g}); an assumption anchored "
                       "on HPL ~8 GFLOP/s fp64 over 4 cores on a Pi 4 with a 64-bit OS "
                       "(Feiereisen 2022, https://feiereisen.net/?page_id=924), not a measurement"),
        "flops_per_frame": flops["flops"],
        "x86_effective_gflops_fp32_p50": x86_gflops,
        "fp32_ms_expected": pi_ms,
        "fp32_ms_range": [1e3 * gflop / PI4_GFLOPS_RANGE[1], 1e3 * gflop / PI4_GFLOPS_RANGE[0]],
        "int8_ms_expected": pi_ms / PI4_INT8_SPEEDUP_ASSUMED,
        "int8_assumption": f"int8 QDQ ~{PI4_INT8_SPEEDUP_ASSUMED:g}x fp32 on ARMv8.0 (no SDOT); unmeasured",
        "share_of_100ms_period_fp32": pi_ms / 100.0,
        "memory_note": (f"FLOPs are not the whole story: the first dense layer's fp32 weights ({fc_mb:.1f} MB) exceed the "
                        f"A72's 1 MB L2, so each frame streams them from DRAM; at an assumed {PI4_DRAM_GB_S_ASSUMED:g} GB/s that "
                        f"alone is ~{fc_mb / PI4_DRAM_GB_S_ASSUMED:.1f} ms (int8: a quarter). The same effect shows here: in the "
                        "10 Hz loop (cache cold after each sleep) inference takes longer than back to back"),
    }
    rt_runtime = Path("/proc/sys/kernel/sched_rt_runtime_us")
    doc["notes"] = [
        "inference_1thread: one frame per session.run, back to back (warm caches; fp32 and int8 alternate in blocks of 250 timed runs, each block after 20 untimed ones); goal p99 <= 2 ms is on the normal-scheduling fp32 figure",
        "inference under SCHED_FIFO runs busy for seconds, so the kernel's RT throttling (sched_rt_runtime_us="
        f"{rt_runtime.read_text().strip() if rt_runtime.exists() else '?'}) parks it ~50 ms per second: that sets its max_ms, not the model",
        "control_loop_10hz: jitter = cycle start - its deadline t0 + k*100 ms (cycle 0 excluded: it defines t0); the runner sleeps to "
        "0.5 ms before the deadline, then spins; inference_in_loop is LanePolicy.act in the runner, cache cold after each sleep",
    ]
    doc["loadavg_end"] = loadavg()
    doc["workdir"] = str(workdir)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    print(json.dumps(doc, indent=1))
    return doc


if __name__ == "__main__":
    main()

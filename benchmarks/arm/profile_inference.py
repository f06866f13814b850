"""Where the arm server's inference time goes: onnxruntime's profile of one frame, by operator type.

    python benchmarks/arm/profile_inference.py MODEL.onnx [MODEL.int8.onnx ...] [--threads 1] [--runs 10]
        [--out benchmarks/results/arm_inference_profile.json]

Each model is loaded as the server loads it (`ArmPolicy`, onnxruntime's full graph optimisation,
`--threads` intra-op threads), run 3 times to warm up and `--runs` times with onnxruntime's
profiler on, on one frame of the model's size. The record: wall time per run (p50, min) and, per
operator type, the kernel time per run and its share, plus the ten slowest nodes. The load
average goes with it: the machine is shared, and a loaded machine stretches every kernel.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from mjxlab.run import provenance as prov
from mjxlab.run.provenance import loadavg

REPO = Path(__file__).resolve().parents[2]
RESULTS = prov.results_dir(REPO / "benchmarks" / "results")
WARMUP = 3


def profile(model: str, threads: int, runs: int) -> dict:
    import onnxruntime as ort

    from mjxlab_deploy.arm.policy_runner import ArmPolicy

    spec = ArmPolicy(model, threads=threads, warmup=False).spec
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.log_severity_level = 3
    opts.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        opts.profile_file_prefix = str(Path(tmp) / "ort")
        session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        feeds = {"image": rng.random((1, 3, spec.image_height, spec.image_width), dtype=np.float32),
                 "state": np.full((1, 5), 90.0, np.float32)}
        wall = []
        for i in range(WARMUP + runs):
            t = time.perf_counter()
            session.run(["actions"], feeds)
            if i >= WARMUP:
                wall.append((time.perf_counter() - t) * 1e3)
        events = json.loads(Path(session.end_profiling()).read_text())
    by_op: Counter[str] = Counter()
    by_node: Counter[str] = Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by_op[e["args"]["op_name"]] += e["dur"]
            by_node[f'{e["args"]["op_name"]} {e["name"].removesuffix("_kernel_time")}'] += e["dur"]
    total = sum(by_op.values())
    per_run = WARMUP + runs  # the profiler records the warm-up runs too
    return {
        "model": model,
        "image": [spec.image_height, spec.image_width],
        "threads": threads,
        "runs": runs,
        "wall_ms": {"p50": round(float(np.percentile(wall, 50)), 1), "min": round(min(wall), 1), "max": round(max(wall), 1)},
        "kernel_ms_per_run": round(total / per_run / 1e3, 1),
        "by_op_type": [{"op": op, "ms_per_run": round(d / per_run / 1e3, 2), "share": round(d / total, 3)}
                       for op, d in by_op.most_common() if d / total >= 0.002],
        "slowest_nodes": [{"node": n, "ms_per_run": round(d / per_run / 1e3, 2)} for n, d in by_node.most_common(10)],
    }


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--out", default=str(RESULTS / "arm_inference_profile.json"))
    args = p.parse_args(argv[1:])
    import onnxruntime as ort

    doc = {**prov.record_header(argv, REPO, f"{prov.cpu_device()}, onnxruntime {ort.__version__} CPU"), "profiles": []}
    for model in args.models:
        before = loadavg()
        result = profile(model, args.threads, args.runs)
        doc["profiles"].append({**result, "loadavg_before": before, "loadavg_after": loadavg()})
        top = ", ".join(f'{o["op"]} {o["ms_per_run"]} ms ({100 * o["share"]:.0f} %)' for o in result["by_op_type"][:4])
        print(f"{model}: {result['wall_ms']} per run; {top}", flush=True)
    prov.write_record(doc, args.out)
    return doc


if __name__ == "__main__":
    main()

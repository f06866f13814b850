"""The quick lane preset's PPO throughput on CPU with XLA's own kernels vs its YNNPACK fusions.

    python benchmarks/lane/cpu_kernels.py [--repeats 3] [--chunks 20] [--out FILE]

Runs `mjxlab bench lane_ppo configs/lane_keeping_quick.yaml` in fresh processes, alternating
mjxlab's default (`--xla_cpu_experimental_ynn_fusion_type=`, no YNNPACK fusions; mjxlab/__init__.py)
with MJXLAB_XLA_DEFAULTS=0 (XLA's own default), so that a busy or throttled machine slows both
alike; records each process's env-steps/s and user+system CPU seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from mjxlab.run import provenance

REPO = Path(__file__).resolve().parents[2]

VARIANTS = {"plain_xla (mjxlab default)": {}, "ynn_fusions (XLA default)": {"MJXLAB_XLA_DEFAULTS": "0"}}


def one_run(extra_env: dict, chunks: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "lane_ppo.json"
        env = {**os.environ, **extra_env}
        env.pop("XLA_FLAGS", None)
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-m", "mjxlab.cli", "bench", "lane_ppo", "configs/lane_keeping_quick.yaml",
                        "--chunks", str(chunks), "--out", str(out)], cwd=REPO, env=env, check=True, capture_output=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        result = json.loads(out.read_text())["results"]
    return {"env_steps_per_s": result["env_steps_per_s"], "compile_s": result["compile_s"],
            "process_cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=20)
    ap.add_argument("--out", type=Path, default=provenance.results_dir(REPO / "benchmarks" / "results") / "cpu_xla_kernels_lane_quick.json")
    args = ap.parse_args()
    record = {**provenance.record_header(sys.argv, REPO, provenance.cpu_device()), "benchmark": "cpu_xla_kernels_lane_quick",
              "runs": {name: [] for name in VARIANTS}}
    for _ in range(args.repeats):
        for name, extra in VARIANTS.items():
            run = one_run(extra, args.chunks)
            record["runs"][name].append(run)
            print(f"{name:28s} {run['env_steps_per_s']:8,.0f} env-steps/s  ({run['process_cpu_s']:.0f} CPU s)", flush=True)
    median = {name: statistics.median(r["env_steps_per_s"] for r in runs) for name, runs in record["runs"].items()}
    plain, ynn = median.values()
    record.update(median_env_steps_per_s=median, speedup_plain_over_ynn=plain / ynn)
    provenance.write_record(record, args.out)
    print(f"median: plain XLA {plain:,.0f}, YNN fusions {ynn:,.0f} env-steps/s: {plain / ynn:.2f}x  ({args.out})")


if __name__ == "__main__":
    main()

"""Where one PPO chunk's time goes: a jax.profiler trace of the training loop's own chunk, summarised.

    python benchmarks/gpu/profile_update.py configs/lane_keeping.yaml [key=value ...] [--out FILE]

Compiles and runs the chunk once, traces the next one, and writes the ops with the most total time
(per trace process: host threads and each device stream) with their share of the traced time, so a
record says which kernels bound the update. Works on CPU too (the host process holds the XLA ops).
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def summarise(trace_file: Path, top: int) -> dict:
    events = json.load(gzip.open(trace_file))["traceEvents"]
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    per_process: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for e in events:
        if e.get("ph") == "X" and "dur" in e:
            proc = names.get(e["pid"], str(e["pid"]))
            per_process[proc][e["name"]] += e["dur"]
            counts[proc][e["name"]] += 1
    out = {}
    for proc, totals in per_process.items():
        span = sum(totals.values())
        out[proc] = [{"op": name[:160], "total_ms": us / 1e3, "calls": counts[proc][name], "share_of_process_time": us / span}
                     for name, us in totals.most_common(top)]
    return out


def main() -> None:
    import jax

    from mjxlab import config as config_lib
    from mjxlab.run import loop as loop_lib
    from mjxlab.run import provenance
    from mjxlab.tasks.lane_keeping import job

    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("items", nargs="*")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--out", type=Path, default=provenance.results_dir(REPO / "benchmarks" / "results") / "lane_update_profile.json")
    args = ap.parse_args()
    cfg = config_lib.load_config(args.config, args.items)
    _, ppo = job.build_ppo(cfg)
    programs = loop_lib.build_programs(ppo, cfg.loop.num_seeds, cfg.loop.devices)
    record = {**provenance.record_header(sys.argv, REPO, provenance.jax_device()), "benchmark": "lane_update_profile",
              "jax": jax.__version__, "num_envs": cfg.ppo.num_envs, "updates_per_chunk": ppo.updates_per_chunk}
    with jax.set_mesh(programs.mesh):
        t = time.time()
        state = programs.init(loop_lib.seed_keys(0, cfg.loop.num_seeds))
        state, m = programs.chunk(state)
        jax.block_until_ready(m)
        record["compile_and_first_chunk_s"] = time.time() - t
        with tempfile.TemporaryDirectory() as tmp:
            jax.profiler.start_trace(tmp)
            t = time.time()
            state, m = programs.chunk(state)
            jax.block_until_ready(m)
            record["traced_chunk_s"] = time.time() - t
            jax.profiler.stop_trace()
            trace = sorted(Path(tmp).rglob("*.trace.json.gz"))[-1]
            record["top_ops"] = summarise(trace, args.top)
    steps = ppo.updates_per_chunk * ppo.steps_per_update * cfg.loop.num_seeds
    record["env_steps_per_s_traced"] = steps / record["traced_chunk_s"]
    provenance.write_record(record, args.out)
    for proc, ops in record["top_ops"].items():
        print(proc)
        for op in ops[:8]:
            print(f"  {op['total_ms']:10.1f} ms {op['share_of_process_time']:6.1%} x{op['calls']:<5d} {op['op'][:90]}")


if __name__ == "__main__":
    main()

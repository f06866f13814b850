"""Where one PPO chunk's time goes: a jax.profiler trace of the training loop's own chunk, summarised.

    python benchmarks/gpu/profile_update.py configs/lane_keeping.yaml [key=value ...] [--out FILE]

Compiles and runs the chunk once, traces the next one, and writes the ops with the most total time
(per trace process: host threads and each device stream) with their share of the traced time, so a
record says which kernels bound the update. Works on CPU too (the host process holds the XLA ops).
`--brax-updates N` also traces brax's PPO on the same env and network for N updates, so the two
updates' kernels sit side by side.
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


def summarise(trace_file: Path, top: int) -> tuple[dict, dict]:
    """(top ops per trace process, total event ms per trace process) of one trace file."""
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
    return out, {proc: sum(totals.values()) / 1e3 for proc, totals in per_process.items()}


def trace_of(fn, top: int) -> tuple[float, dict, dict]:
    """(seconds, top ops per trace process, total event ms per process) of one call of fn."""
    import jax

    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        t = time.time()
        fn()
        seconds = time.time() - t
        jax.profiler.stop_trace()
        return (seconds, *summarise(sorted(Path(tmp).rglob("*.trace.json.gz"))[-1], top))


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
    ap.add_argument("--brax-updates", type=int, default=0, help="also trace brax PPO for this many updates (same env and sizes)")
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
        record["traced_chunk_s"], record["top_ops"], record["process_ms"] = trace_of(
            lambda: jax.block_until_ready(programs.chunk(state)[1]), args.top)
    steps = ppo.updates_per_chunk * ppo.steps_per_update * cfg.loop.num_seeds
    record["env_steps_per_s_traced"] = steps / record["traced_chunk_s"]
    provenance.write_record(record, args.out)
    if args.brax_updates:
        # brax's PPO on the same env and network sizes (tasks/lane_keeping/brax_peer.py); its train() compiles inside,
        # so the whole call is traced: compare the device streams' kernel totals per update, not the wall-clock
        from mjxlab.tasks.lane_keeping import brax_peer

        brax_steps = args.brax_updates * ppo.steps_per_update
        record["brax"] = {"updates": args.brax_updates, "env_steps": brax_steps, "note": "whole brax_ppo.train call incl. compile "
                          "and its step-0 and final evals (num_evals=2); per-update figures from the device streams"}
        record["brax"]["traced_s"], record["brax"]["top_ops"], record["brax"]["process_ms"] = trace_of(
            lambda: brax_peer.train_brax(cfg, brax_steps, num_evals=2), args.top)
        record["ours_process_ms_per_update"] = {k: v / ppo.updates_per_chunk for k, v in record["process_ms"].items()}
        record["brax_process_ms_per_update"] = {k: v / args.brax_updates for k, v in record["brax"]["process_ms"].items()}
        provenance.write_record(record, args.out)
        print("ms per update, by trace process (ours | brax):")
        for k in sorted(set(record["ours_process_ms_per_update"]) | set(record["brax_process_ms_per_update"])):
            print(f"  {record['ours_process_ms_per_update'].get(k, 0):10.1f} | {record['brax_process_ms_per_update'].get(k, 0):10.1f}  {k[:80]}")
    for proc, ops in record["top_ops"].items():
        print(proc)
        for op in ops[:8]:
            print(f"  {op['total_ms']:10.1f} ms {op['share_of_process_time']:6.1%} x{op['calls']:<5d} {op['op'][:90]}")


if __name__ == "__main__":
    main()

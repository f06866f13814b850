"""How much memory one PPO update of a lane config asks for, as XLA plans it.

    python benchmarks/lane/ppo_memory.py configs/lane_keeping.yaml --envs 256 512 --rollout-obs float32 uint8_levels [key=value ...]

Compiles `PPO.update` (no run: only `jax.eval_shape` of the state) and writes XLA's memory analysis
(argument, output and temporary bytes) per env count and `ppo.rollout_obs`, so the bytes per env can
be read off and scaled to a GPU's env count. On the GPU, 4096 envs of the full config with 256
courses asked for 65.85 GiB and compiled for ~5 min (2026-12-24); this finds where that goes without
a GPU. Writes benchmarks/results/lane_ppo_memory_<backend>.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from mjxlab import config as config_lib
from mjxlab.run import provenance
from mjxlab.tasks.lane_keeping import job

REPO = Path(__file__).resolve().parents[2]


def update_memory(cfg: job.Config) -> dict:
    _, ppo = job.build_ppo(cfg)
    t0 = time.perf_counter()
    state = jax.eval_shape(ppo.init, jax.random.PRNGKey(0))
    analysis = jax.jit(ppo.update).lower(state).compile().memory_analysis()
    return {"compile_s": round(time.perf_counter() - t0, 1), "argument_gb": analysis.argument_size_in_bytes / 1e9,
            "output_gb": analysis.output_size_in_bytes / 1e9, "temp_gb": analysis.temp_size_in_bytes / 1e9}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("overrides", nargs="*", help="key=value items applied after the config")
    ap.add_argument("--envs", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--rollout-obs", nargs="+", default=["float32", "uint8_levels"])
    ap.add_argument("--out", type=Path, help="default: benchmarks/results/lane_ppo_memory_<backend>.json")
    args = ap.parse_args(argv)
    device = provenance.backend_device()
    record = {**provenance.record_header(sys.argv if argv is None else ["benchmarks/lane/ppo_memory.py", *argv], REPO, device),
              "benchmark": "lane_ppo_memory", "jax": jax.__version__, "config": str(args.config), "overrides": args.overrides, "results": []}
    out = args.out or provenance.results_dir(REPO / "benchmarks" / "results") / f"lane_ppo_memory_{jax.default_backend()}.json"
    for how in args.rollout_obs:
        for envs in args.envs:
            cfg = config_lib.load_config(args.config, [*args.overrides, f"ppo.num_envs={envs}", f"ppo.rollout_obs={how}"])
            row = {"num_envs": envs, "rollout_obs": how, **update_memory(cfg)}
            row["temp_mb_per_env"] = row["temp_gb"] * 1e3 / envs
            record["results"].append(row)
            print(json.dumps(row), flush=True)
            provenance.write_record(record, out)  # after every row: a cut run keeps what it measured
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

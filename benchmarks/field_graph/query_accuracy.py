"""The query API from the pipeline's predicted beliefs vs MJX ground truth on held-out scenes.

    python benchmarks/field_graph/query_accuracy.py --config configs/field_graph_quick.yaml --scenes 16
    python benchmarks/field_graph/query_accuracy.py --run runs/field_graph-<stamp> --scenes 64

Trains the config's staged schedule first unless --run names a finished run, then runs
`job.evaluate` with eval.query_scenes / eval.query_what_if and writes the held-out metrics and the
query accuracy (tasks/field_graph/query_eval.py) with their provenance to
benchmarks/results/field_graph_query_accuracy_<name>.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mjxlab import config as config_lib
from mjxlab.run import provenance
from mjxlab.run.rundir import RunDir
from mjxlab.tasks.field_graph import job

REPO = Path(__file__).resolve().parents[2]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="train this field_graph config first")
    src.add_argument("--run", help="a finished field_graph run directory")
    p.add_argument("--scenes", type=int, default=16, help="held-out scenes asked (eval.query_scenes)")
    p.add_argument("--no-what-if", action="store_true", help="skip the what-if queries (they step MJX)")
    p.add_argument("--runs", default="/tmp/mjxlab_query_accuracy", help="where --config trains")
    p.add_argument("--name", help="results file suffix (default: the config's stem)")
    args = p.parse_args(argv)

    t0 = time.time()
    if args.config:
        cfg = config_lib.load_config(args.config)
        run = RunDir.create(args.runs, Path(args.config).stem, cfg)
        job.train(cfg, run)
    else:
        run = RunDir.open(args.run)
    train_s = time.time() - t0
    result = job.evaluate(run, job.EvalRequest(query_scenes=args.scenes, query_what_if=not args.no_what_if))
    name = args.name or (Path(args.config).stem if args.config else run.path.name)
    record = {
        "benchmark": "field_graph_query_accuracy", "command": provenance.script_command(repo=REPO),
        "commit": provenance.commit(REPO, dirty=True), "date": provenance.utc_date(),
        "device": provenance.jax_device(), "cpu": provenance.cpu_device(), "loadavg": provenance.loadavg(),
        "run": str(run.path), "train_seconds": train_s if args.config else None,
        "notes": ["query accuracy: tasks/field_graph/query_eval.py (docs/field_graph/field_and_queries.md)",
                  "per-answer rows: <run>/eval/query_rows.json"],
        **{schedule: {"queries": r.get("queries"), "metrics": r["metrics"]} for schedule, r in result.items()},
    }
    out = provenance.results_dir(REPO / "benchmarks" / "results") / f"field_graph_query_accuracy_{name}.json"
    out.write_text(json.dumps(record, indent=1))
    print(json.dumps({k: v for k, v in record.items() if k != "notes"}, indent=1))
    print("wrote", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

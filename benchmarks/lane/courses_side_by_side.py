"""What training on a distribution of courses buys: two runs' held-out evaluations side by side.

    python benchmarks/lane/courses_side_by_side.py --eval NAME=RUN/eval/last-courses-gen1000-1031 \
        --eval NAME2=RUN2/eval/last-courses-gen1000-1031 [--extra NAME=EVAL_DIR ...] --name courses_quick

Each --eval is a directory `mjxlab eval RUN --generate ...` (or `--tracks ...`) wrote; its
summary.json holds the per-course and pooled figures. --extra adds evaluations (e.g. carolo_alt)
reported beside, not plotted. Writes benchmarks/results/lane_<name>.json and a PNG of per-course
median progress and lap completion for every --eval.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mjxlab.run import provenance as prov

REPO = Path(__file__).resolve().parents[2]
POOLED = ("progress_median", "progress_iqr", "lap_completion_rate", "outer/progress_median", "outer/lap_completion_rate",
          "inner/progress_median", "inner/lap_completion_rate", "segment/intersection_success_rate",
          "segment/crosswalk_success_rate", "departures/straight", "departures/curve_r<1m", "departures/curve_r1-2m",
          "departures/curve_r2-5m", "departures/crossing", "departures/zebra", "episodes", "checkpoint", "env_steps")


def named_dirs(items: list[str]) -> dict[str, Path]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not (Path(path) / "summary.json").exists():
            raise SystemExit(f"{item!r}: give NAME=EVAL_DIR, a directory with the summary.json of `mjxlab eval`")
        out[name] = Path(path)
    return out


def pooled(summary: dict) -> dict:
    return {k: summary[k] for k in POOLED if k in summary}


def plot(per_course: dict[str, list[dict]], path: Path) -> None:
    from mjxlab.run.plots import subplots

    fig, axes = subplots(2, 1, figsize=(12, 6), sharex=True)
    names = [c["course"] for c in next(iter(per_course.values()))]
    width = 0.8 / len(per_course)
    for i, (label, courses) in enumerate(per_course.items()):
        x = [j + i * width for j in range(len(courses))]
        axes[0].bar(x, [c["progress_median"] for c in courses], width, label=label)
        axes[1].bar(x, [c["lap_completion_rate"] for c in courses], width, label=label)
    axes[0].set(ylabel="median progress", ylim=(0, 1.05), title="held-out courses, both lanes, deterministic spawns")
    axes[1].set(ylabel="lap completion", ylim=(0, 1.05))
    axes[1].set_xticks(range(len(names)), names, rotation=90, fontsize=7)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval", action="append", required=True, help="NAME=EVAL_DIR, plotted (same courses for all)")
    ap.add_argument("--extra", action="append", default=[], help="NAME=EVAL_DIR, reported only")
    ap.add_argument("--name", required=True)
    ap.add_argument("--note", default="")
    ap.add_argument("--out", type=Path, default=prov.results_dir(REPO / "benchmarks" / "results"))
    args = ap.parse_args(argv)
    evals, extra = named_dirs(args.eval), named_dirs(args.extra)
    summaries = {k: json.loads((d / "summary.json").read_text()) for k, d in {**evals, **extra}.items()}
    per_course = {k: summaries[k]["per_course"] for k in evals}
    courses = [[c["course"] for c in v] for v in per_course.values()]
    if any(c != courses[0] for c in courses):
        raise SystemExit("the --eval directories evaluated different courses; compare runs on the same held-out set")
    record = {**prov.record_header(sys.argv, REPO, prov.cpu_device()), "benchmark": "lane_courses_side_by_side",
              "note": args.note, "eval_dirs": {k: str(v) for k, v in {**evals, **extra}.items()},
              "pooled": {k: pooled(s) for k, s in summaries.items()},
              "per_course": {k: [{"course": c["course"], "progress_median": c["progress_median"], "lap_completion_rate": c["lap_completion_rate"]}
                                 for c in v] for k, v in per_course.items()}}
    out = prov.write_record(record, args.out / f"lane_{args.name}.json")
    plot(per_course, out.with_suffix(".png"))
    for k, p in record["pooled"].items():
        print(f"{k:>24}: progress median {p['progress_median']:.3f}, laps {p['lap_completion_rate']:.1%} of {p['episodes']}")
    print(f"written: {out}, {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Seed sweeps that outgrow one program: a job array through submitit, and the summary of runs.

    mjxlab sweep CONFIG --seeds 0-7                         one program, seeds vmapped, sharded over devices
    mjxlab sweep CONFIG --seeds 0-63 --launcher slurm --partition gpu --gpus-per-job 1
    mjxlab sweep --summarise runs/lane_keeping-sweep-20261214-120000 [more run dirs or folders]

A job launcher (`slurm`, or `submitit-local`: the same array as processes on this machine) makes
one run directory per job inside `<runs>/<name>-sweep-<timestamp>/` before submitting, and each job
is `mjxlab train --resume RUN_DIR`: a fresh directory trains from scratch, one with checkpoints
continues. So a job that SLURM preempts or times out is requeued and resumes (submitit's
`Checkpointable`), and any unfinished run can be resumed by hand the same way.

The summary reads each run's `metrics.jsonl` (and `summary.json` when training finished): a
vmapped run holds several seeds (its rows log the metric's per-seed values as `<metric>_per_seed`),
a job's run holds one or a few. Runs whose configs differ in more than the seed are grouped apart.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import submitit
import yaml

from mjxlab import config as config_lib
from mjxlab import jobs
from mjxlab.run.rundir import RunDir, read_jsonl

LAUNCHERS = ("local", "slurm", "submitit-local")
SEED_KEYS = ("loop.seed", "loop.num_seeds", "loop.devices")  # what may differ between runs of one config
DEFAULT_METRIC = "eval/progress_median"


# ----------------------------------------------------------------------------- launching


def seed_groups(seeds: Sequence[int], seeds_per_job: int) -> list[list[int]]:
    """Consecutive seeds, `seeds_per_job` to a job (a job vmaps its group in one program)."""
    if seeds_per_job < 1:
        raise config_lib.ConfigError(f"--seeds-per-job {seeds_per_job}: give 1 or more")
    groups = [list(seeds[i:i + seeds_per_job]) for i in range(0, len(seeds), seeds_per_job)]
    for group in groups:
        if group != list(range(group[0], group[0] + len(group))):
            raise config_lib.ConfigError(f"seeds {group} share a job and must be consecutive; use --seeds-per-job 1 or a range like 0-7")
    return groups


def prepare_runs(cfg: Any, groups: list[list[int]], root: str | Path, name: str) -> tuple[Path, list[RunDir]]:
    """The sweep folder (with the base config) and one run directory per job, each with its resolved config."""
    stem = f"{name}-sweep-{time.strftime('%Y%m%d-%H%M%S')}"
    sweep_dir, suffix = Path(root) / stem, 1
    while sweep_dir.exists():
        sweep_dir, suffix = Path(root) / f"{stem}-{suffix}", suffix + 1
    sweep_dir.mkdir(parents=True)
    (sweep_dir / "base_config.yaml").write_text(config_lib.to_yaml(cfg))
    runs = []
    for group in groups:
        overrides = [f"loop.seed={group[0]}", f"loop.num_seeds={len(group)}"]
        job_cfg = config_lib.build(type(cfg), config_lib.to_dict(cfg), overrides)
        label = f"seed{group[0]}" if len(group) == 1 else f"seeds{group[0]}-{group[-1]}"
        runs.append(RunDir.create(sweep_dir, label, job_cfg, stamp=False))
    return sweep_dir, runs


class TrainRun(submitit.helpers.Checkpointable):
    """One job of the array: `mjxlab train --resume RUN_DIR`.

    On preemption or timeout submitit calls `checkpoint` (inherited), which requeues this same
    call; it resumes from the run's last checkpoint.
    """

    def __call__(self, run_dir: str) -> dict:
        return jobs.resume(run_dir)


@dataclass(frozen=True)
class JobOptions:
    """What each job asks the scheduler for (generic submitit names; slurm_* extras pass through)."""

    timeout_min: int = 240
    gpus_per_job: int = 1
    cpus_per_job: int = 8
    partition: str | None = None
    max_parallel: int = 256  # jobs of the array running at once
    extra: dict = field(default_factory=dict)  # e.g. {"slurm_account": "x", "slurm_qos": "y"}


def check_launcher(launcher: str) -> None:
    if launcher not in LAUNCHERS[1:]:
        raise config_lib.ConfigError(f"job launcher {launcher!r}; valid: {', '.join(LAUNCHERS[1:])} (`local` runs in-process)")
    if launcher == "slurm" and shutil.which("sbatch") is None:
        raise config_lib.ConfigError(
            "--launcher slurm needs SLURM (no `sbatch` on PATH); on one machine use --launcher local "
            "(one program, seeds sharded over the devices) or --launcher submitit-local (one process per job)"
        )


def make_executor(launcher: str, folder: Path, options: JobOptions):
    """A submitit executor: SLURM's, or its LocalExecutor (the jobs as processes on this machine)."""
    check_launcher(launcher)
    cluster = {"slurm": "slurm", "submitit-local": "local"}[launcher]
    executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
    params: dict[str, Any] = dict(timeout_min=options.timeout_min, cpus_per_task=options.cpus_per_job, tasks_per_node=1,
                                  name="mjxlab", slurm_array_parallelism=options.max_parallel)
    if cluster == "slurm":  # every local job would get the same GPUs: leave the machine's visible devices alone
        params["gpus_per_node"] = options.gpus_per_job
    if options.partition:
        params["slurm_partition"] = options.partition
    try:
        executor.update_parameters(**params, **options.extra)
    except (NameError, AssertionError) as err:
        raise config_lib.ConfigError(f"scheduler option rejected by submitit: {str(err).splitlines()[0]}") from None
    return executor


def launch(cfg: Any, seeds: Sequence[int], launcher: str, root: str | Path, name: str, seeds_per_job: int = 1,
           options: JobOptions = JobOptions(), wait: bool = False) -> dict:
    """Submit the sweep as a job array; returns (and writes to sweep.json) where everything is."""
    check_launcher(launcher)
    groups = seed_groups(seeds, seeds_per_job)
    sweep_dir, runs = prepare_runs(cfg, groups, Path(root).absolute(), name)
    executor = make_executor(launcher, sweep_dir / "submitit", options)
    submitted = executor.map_array(TrainRun(), [str(run.path) for run in runs])
    record = {
        "launcher": launcher,
        "sweep_dir": str(sweep_dir),
        "submitted": time.strftime("%Y-%m-%d %H:%M:%S"),
        "jobs": [{"job_id": job.job_id, "seeds": group, "run_dir": str(run.path)} for job, group, run in zip(submitted, groups, runs)],
        "resume_one": "mjxlab train --resume RUN_DIR",
        "summarise": f"mjxlab sweep --summarise {sweep_dir}",
    }
    (sweep_dir / "sweep.json").write_text(json.dumps(record, indent=1))
    if wait:
        failed = []
        for job, run in zip(submitted, runs):
            try:
                job.result()
            except Exception as err:  # noqa: BLE001 - report every failed job, not just the first
                failed.append(f"{run.path} (job {job.job_id}): {str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__}; log {job.paths.stderr}")
        record["failed"] = failed
        (sweep_dir / "sweep.json").write_text(json.dumps(record, indent=1))
    return record


# ----------------------------------------------------------------------------- summarising


def find_runs(paths: Sequence[str | Path]) -> list[Path]:
    """Run directories among `paths`: run dirs themselves, folders holding them (any depth), globs."""
    found: list[Path] = []
    for item in paths:
        item = Path(item)
        matches = [Path(m) for m in sorted(glob.glob(str(item)))] if any(c in str(item) for c in "*?[") else [item]
        if not matches or not all(m.exists() for m in matches):
            raise FileNotFoundError(f"{item}: no such run directory or folder")
        for match in matches:
            if (match / "config.yaml").is_file():
                found.append(match)
            else:
                found.extend(p.parent for p in sorted(match.rglob("config.yaml")))
    unique = list(dict.fromkeys(p.resolve() for p in found))
    if not unique:
        raise FileNotFoundError(f"no run directories (folders with a config.yaml) in {', '.join(map(str, paths))}")
    return unique


@dataclass
class SeedResult:
    """One trained seed of one run directory."""

    run: Path
    seed: int
    config_key: str  # the config with the seed keys left out (runs of one config share it)
    env_steps: np.ndarray  # per seed, where the metric was logged
    curve: np.ndarray | None  # the metric there; None when the run logged only the seeds' aggregate
    last: float  # the metric's last logged value
    final: dict[str, float]  # summary.json final_eval's per_seed_* values of this seed
    env_steps_total: float  # this seed's env steps
    train_wall_clock_s: float


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def read_run(run: Path, metric: str = DEFAULT_METRIC) -> tuple[list[SeedResult], np.ndarray | None]:
    """The seeds of one run directory, and the aggregate curve when per-seed values were not logged."""
    cfg = _flat(yaml.safe_load((run / "config.yaml").read_text()))
    first, count = int(cfg.get("loop.seed", 0)), int(cfg.get("loop.num_seeds", 1))
    key = json.dumps({k: v for k, v in sorted(cfg.items()) if k not in SEED_KEYS}, default=str)
    rows = read_jsonl(run / "metrics.jsonl")
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    final_eval = summary.get("final_eval", {})
    per_seed_key = f"{metric}_per_seed"
    logged = [r for r in rows if isinstance(r.get(per_seed_key), list) and len(r[per_seed_key]) == count]
    if not logged and count == 1:  # one seed: the metric itself is that seed's
        logged = [dict(r, **{per_seed_key: [r[metric]]}) for r in rows if isinstance(r.get(metric), (int, float))]
    aggregate = None
    if logged:
        steps = np.array([r["env_steps"] / count for r in logged], float)
        values = np.array([r[per_seed_key] for r in logged], float)  # [points, seeds]
    else:
        agg = [r for r in rows if isinstance(r.get(metric), (int, float))]
        steps = np.array([r["env_steps"] / count for r in agg], float)
        values = None
        aggregate = np.array([steps, [r[metric] for r in agg]]) if agg else None
    last_row = rows[-1] if rows else {}
    wall = float(summary.get("train_wall_clock_s", last_row.get("wall_clock_s", math.nan)))
    seeds = []
    for i in range(count):
        final = {k[len("per_seed_"):]: float(v[i]) for k, v in final_eval.items() if k.startswith("per_seed_") and isinstance(v, list) and len(v) == count}
        seeds.append(SeedResult(
            run=run, seed=first + i, config_key=key, env_steps=steps,
            curve=values[:, i] if values is not None else None,
            last=float(values[-1, i]) if values is not None and len(values) else (float(aggregate[1, -1]) if aggregate is not None else math.nan),
            final=final, env_steps_total=float(last_row.get("env_steps", 0)) / count, train_wall_clock_s=wall,
        ))
    return seeds, aggregate


def _quartiles(values: Sequence[float]) -> tuple[float, float, float]:
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if not len(v):
        return math.nan, math.nan, math.nan
    q25, q50, q75 = np.percentile(v, [25, 50, 75])
    return float(q50), float(q25), float(q75)


def _group_labels(keys: list[str]) -> dict[str, str]:
    """'ppo.learning_rate=0.001' for the keys in which groups differ; 'all runs' for one group."""
    if len(keys) == 1:
        return {keys[0]: "all runs"}
    configs = {k: json.loads(k) for k in keys}
    varying = sorted({name for c in configs.values() for name in c if any(c.get(name) != o.get(name) for o in configs.values())})
    return {k: ", ".join(f"{name}={c.get(name)}" for name in varying) for k, c in configs.items()}


def summarise(paths: Sequence[str | Path], out: Path | None = None, metric: str = DEFAULT_METRIC) -> dict:
    """Collect run directories into one table (markdown, CSV, JSON) and a curve plot; returns the table.

    Writes summary.md, summary.csv, summary.json and summary.png into `out` (default: the folder that
    holds all the runs).
    """
    found = find_runs(paths)
    runs = [r for r in found if (r / "metrics.jsonl").exists()]
    not_started = [str(r) for r in found if r not in runs]
    if not runs:
        raise FileNotFoundError(f"none of the {len(found)} run directories has logged metrics yet: {', '.join(not_started)}")
    seeds: list[SeedResult] = []
    aggregates: dict[str, list[np.ndarray]] = {}
    for run in runs:
        run_seeds, aggregate = read_run(run, metric)
        seeds.extend(run_seeds)
        if aggregate is not None and run_seeds:
            aggregates.setdefault(run_seeds[0].config_key, []).append(aggregate)
    keys = list(dict.fromkeys(s.config_key for s in seeds))
    labels = _group_labels(keys)
    final_names = sorted({name for s in seeds for name in s.final})
    groups = []
    for key in keys:
        members = [s for s in seeds if s.config_key == key]
        row: dict[str, Any] = {"group": labels[key], "runs": len({s.run for s in members}), "seeds": len(members)}
        row[f"last {metric}"] = _quartiles([s.last for s in members])
        for name in final_names:
            row[f"final {name}"] = _quartiles([s.final.get(name, math.nan) for s in members])
        row["env steps per seed"] = _quartiles([s.env_steps_total for s in members])[0]
        row["train wall-clock s"] = _quartiles([s.train_wall_clock_s for s in members])[0]
        groups.append(row)
    per_seed = [{"group": labels[s.config_key], "run": str(s.run), "seed": s.seed, f"last {metric}": s.last,
                 **{f"final {n}": s.final.get(n, math.nan) for n in final_names},
                 "env steps": s.env_steps_total, "train wall-clock s": s.train_wall_clock_s} for s in seeds]
    out = Path(out) if out else _common_folder(runs)
    out.mkdir(parents=True, exist_ok=True)
    markdown = _markdown(groups, per_seed) + (f"\nNot started (no metrics.jsonl): {', '.join(not_started)}\n" if not_started else "")
    (out / "summary.md").write_text(markdown)
    (out / "summary.csv").write_text(_csv(per_seed))
    table = {"metric": metric, "groups": [{k: _json_value(v) for k, v in g.items()} for g in groups],
             "seeds": [{k: _json_value(v) for k, v in s.items()} for s in per_seed], "not_started": not_started}
    (out / "summary.json").write_text(json.dumps(table, indent=1))
    plot_curves(seeds, aggregates, labels, metric, out / "summary.png")
    table.update(markdown=markdown, out=str(out), files=[str(out / f) for f in ("summary.md", "summary.csv", "summary.json", "summary.png")])
    return table


def _common_folder(runs: list[Path]) -> Path:
    parents = {r.parent for r in runs}
    if len(parents) == 1:
        return parents.pop()
    import os

    return Path(os.path.commonpath([str(r) for r in runs]))


def _json_value(v: Any) -> Any:
    if isinstance(v, tuple):
        return {"median": _json_value(v[0]), "q25": _json_value(v[1]), "q75": _json_value(v[2])}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _cell(v: Any) -> str:
    if isinstance(v, tuple):
        return "n/a" if not math.isfinite(v[0]) else f"{v[0]:.3g} [{v[1]:.3g}, {v[2]:.3g}]"
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else (f"{v:,.0f}" if abs(v) >= 1000 else f"{v:.3g}")
    return str(v)


def _markdown(groups: list[dict], per_seed: list[dict]) -> str:
    def table(rows: list[dict]) -> str:
        head = list(rows[0])
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(_cell(r[h]) for h in head) + " |" for r in rows]
        return "\n".join(lines)

    return ("## Sweep summary: median [25%, 75%] across seeds\n\n" + table(groups) +
            "\n\n## Seeds\n\n" + table([{k: (Path(v).name if k == "run" else v) for k, v in r.items()} for r in per_seed]) + "\n")


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def seed_band(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, median, q25, q75) across curves, each interpolated onto the union of their x (NaN outside its range)."""
    x = np.unique(np.concatenate([c[0] for c in curves]))
    ys = np.array([np.where((x >= cx.min()) & (x <= cx.max()), np.interp(x, cx, cy), np.nan) for cx, cy in curves])
    q25, q50, q75 = np.nanpercentile(ys, [25, 50, 75], axis=0)
    return x, q50, q25, q75


def plot_curves(seeds: list[SeedResult], aggregates: dict[str, list[np.ndarray]], labels: dict[str, str], metric: str, path: Path) -> None:
    """Median and IQR across seeds of `metric` against env steps per seed, one line per config group."""
    from mjxlab.run.plots import subplots

    fig, ax = subplots(figsize=(7, 4.2))
    for key, label in labels.items():
        curves = [(s.env_steps, s.curve) for s in seeds if s.config_key == key and s.curve is not None and len(s.curve)]
        curves += [(a[0], a[1]) for a in aggregates.get(key, []) if a.shape[1]]  # runs that logged only the seeds' median
        if not curves:
            continue
        x, mid, lo, hi = seed_band(curves)
        medians = len(aggregates.get(key, []))
        parts = [f"{len(curves) - medians} seeds"] if len(curves) > medians else []
        parts += [f"{medians} run(s) with only the seeds' median logged"] if medians else []
        count = ", ".join(parts)
        (line,) = ax.plot(x, mid, marker=".", label=f"{label} ({count})")
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, linewidth=0)
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel(f"{metric} (median, IQR across seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)

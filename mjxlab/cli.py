"""`mjxlab` command line: train, eval, export, sweep, bench, experiment.

    mjxlab configs                                      the configs that ship, one line each
    mjxlab train configs/lane_keeping_quick.yaml [key=value ...] [--show]
    mjxlab train --resume runs/lane_keeping_quick-20261214-120000
    mjxlab eval RUN_OR_CKPT [the job's options]        (`mjxlab eval RUN --help` lists them)
    mjxlab export RUN_OR_CKPT --out FILE [the exporter's options, e.g. --opset 17 --quantize int8]
    mjxlab sweep configs/lane_keeping.yaml --seeds 0-4 [key=value ...] [--launcher local|slurm|submitit-local]
    mjxlab sweep --summarise RUN_DIRS_OR_FOLDERS ...
    mjxlab bench NAME [args]
    mjxlab experiment NAME [CONFIG] [key=value ...]
    mjxlab COMMAND [args]     a command a task registers (registry.COMMANDS), e.g.
                              `mjxlab query --scene-seed 3 grasp_band 0`
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path

from mjxlab import config as config_lib
from mjxlab import registry


def _split_config_and_overrides(items: list[str]) -> tuple[str | None, list[str]]:
    config = None
    overrides = []
    for item in items:
        if "=" in item:
            overrides.append(item)
        elif config is None:
            config = item
        else:
            raise config_lib.ConfigError(f"unexpected argument {item!r}: give one config file, then key=value overrides")
    return config, overrides


def parse_seeds(text: str, consecutive: bool = True) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '1,3,5' -> [1, 3, 5] (with consecutive=False: one program needs a range)."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-")
                seeds.extend(range(int(lo), int(hi) + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise config_lib.ConfigError(f"--seeds {text!r}: expected a range like 0-4 or a list like 1,3,5") from None
    if consecutive and seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise config_lib.ConfigError(f"--seeds {text!r}: seeds train vmapped in one program and must be consecutive (e.g. 0-4)")
    return seeds


def import_mjx_quietly() -> None:
    """Import MuJoCo MJX without its "Failed to import warp" lines.

    `mujoco.mjx` prints them on import when the optional NVIDIA Warp backend (`warp-lang`) is not
    installed; mjxlab runs MJX's JAX backend, which needs no Warp, so the lines say nothing to a
    user. Anything else MJX prints on import still shows.
    """
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        import mujoco.mjx  # noqa: F401
    rest = [line for line in captured.getvalue().splitlines() if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp"))]
    if rest:
        print("\n".join(rest))


def cmd_train(args: argparse.Namespace) -> int:
    if getattr(args, "show", False):
        return _show_config(args)
    import_mjx_quietly()
    from mjxlab import jobs, parallel
    from mjxlab.run.rundir import RunDir

    started = time.time()
    if args.resume:
        if args.items:
            raise config_lib.ConfigError("--resume takes no config or overrides: a run resumes with the config it was started with")
        run = RunDir.open(args.resume)
        print(f"run directory: {run.path} (resuming with its config.yaml)")
        summary = jobs.resume(args.resume)
        print(final_report(summary, run, time.time() - started))
        return 0
    parallel.initialize_distributed()  # several hosts, when the environment says so (docs/multi_gpu.md)
    path, overrides = _split_config_and_overrides(args.items)
    if path is None:
        raise config_lib.ConfigError("give a config file, e.g. `mjxlab train configs/lane_keeping_quick.yaml` (`mjxlab configs` lists them)")
    cfg = _load_train_config(path, overrides, args.seeds)
    created = RunDir.create(args.runs, args.name or Path(path).stem, cfg) if parallel.is_primary() else None
    run = RunDir.open(parallel.agree_on_path(created.path if created else None))
    print(f"config: {path}" + (f" with {' '.join(overrides)}" if overrides else "") + f" (task {cfg.task}); "
          f"resolved: {run.path / 'config.yaml'}")
    print(f"run directory: {run.path}")
    summary = jobs.train(cfg, run)
    print(final_report(summary, run, time.time() - started))
    return 0


def _load_train_config(path: str, overrides: list[str], seeds_text: str | None):
    cfg = config_lib.load_config(path, overrides)
    if seeds_text:
        seeds = parse_seeds(seeds_text)
        cfg = config_lib.build(type(cfg), config_lib.to_dict(cfg), [f"loop.seed={seeds[0]}", f"loop.num_seeds={len(seeds)}"])
    return cfg


def _show_config(args: argparse.Namespace) -> int:
    """`mjxlab train CONFIG [overrides] --show`: the resolved config (every key, defaults included), no training."""
    if args.resume:
        raise config_lib.ConfigError(f"--show takes a config file, not --resume; the config of a run is {Path(args.resume) / 'config.yaml'}")
    path, overrides = _split_config_and_overrides(args.items)
    if path is None:
        raise config_lib.ConfigError("--show needs a config file, e.g. `mjxlab train configs/lane_keeping_quick.yaml --show`")
    cfg = _load_train_config(path, overrides, args.seeds)
    print(f"# {path}" + (f" with {' '.join(overrides)}" if overrides else "") + ", resolved: every key below can be "
          f"overridden as key=value (e.g. {_example_override(config_lib.to_dict(cfg))})")
    print(config_lib.to_yaml(cfg), end="")
    return 0


def _example_override(tree: dict, prefix: str = "") -> str | None:
    """The first nested numeric key of a config with its value, e.g. `ppo.num_envs=64`."""
    for key, value in tree.items():
        if isinstance(value, dict):
            found = _example_override(value, f"{prefix}{key}.")
            if found:
                return found
        elif prefix and isinstance(value, (int, float)) and not isinstance(value, bool):
            return f"{prefix}{key}={value}"
    return None


def _minutes(seconds: float) -> str:
    return f"{int(seconds // 60)}:{int(seconds % 60):02d}"


def _eval_line(result: dict) -> str:
    if "headline" in result:
        return result["headline"]
    scalars = [f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in result.items()
               if isinstance(v, (int, float, str)) and not isinstance(v, bool) and k not in ("checkpoint", "eval_dir", "video")]
    return ", ".join(scalars[:8]) + (", ..." if len(scalars) > 8 else "")


def final_report(summary: dict, run, wall_s: float) -> str:
    """What a finished `mjxlab train` prints: the evaluations that matter and the files to open
    (the whole summary is in summary.json)."""
    unit = next((k for k in ("env_steps", "optimizer_steps", "samples") if isinstance(summary.get(k), int)), None)
    head = f"done in {_minutes(wall_s)}"
    if unit:
        head += f": {summary[unit]:,} {unit}"
    if "train_wall_clock_s" in summary:
        head += f", training {_minutes(summary['train_wall_clock_s'])}"
    if "stopped_at_time_limit_s" in summary:
        head += f" (stopped at the time limit of {summary['stopped_at_time_limit_s']:.0f} s)"
    lines = [head]
    for key, name in (("final_eval", "last"), ("final_eval_best", "best")):
        result = summary.get(key)
        if not isinstance(result, dict):
            continue
        if result.get("same_as_last"):
            lines.append("  best checkpoint: the last one")
            continue
        at = f" ({unit} {result['env_steps']:,})" if unit and isinstance(result.get("env_steps"), int) else ""
        lines.append(f"  {name} checkpoint{at}: {_eval_line(result)}")
    lines.append("files:")
    lines += [f"  {label:<16}{where}" for label, where in run_files(run, summary)]
    return "\n".join(lines)


def run_files(run, summary: dict) -> list[tuple[str, str]]:
    """(label, path) of what a run directory holds, for the final report; paths inside it are
    given relative to it (the first row)."""
    p = run.path

    def rel(path) -> str:
        try:
            return str(Path(path).relative_to(p))
        except ValueError:
            return str(path)

    files = [("run directory", f"{p}/")]
    plots = sorted(p.glob("plots/*.png"), reverse=True)  # learning_curves first
    if plots:
        files.append(("plots", ", ".join(rel(f) for f in plots)))
    for key in ("final_eval", "final_eval_best"):
        result = summary.get(key) or {}
        if result.get("eval_dir") and not result.get("same_as_last"):
            video = f" (video: {Path(result['video']).name})" if result.get("video") else ""
            files.append((f"eval ({result.get('checkpoint', '')})", rel(result["eval_dir"]) + "/" + video))
    if not any(label.startswith("eval") for label, _ in files) and any(run.eval.glob("*")):
        files.append(("eval", "eval/"))
    # numbered by the run's step counter, which phases (checkpoints/<phase>/<step>) share
    numbered = sorted((d for d in run.checkpoints.rglob("*") if d.is_dir() and d.name.isdigit() and d.parent.name != "best"),
                      key=lambda d: (int(d.name), d.stat().st_mtime))
    if numbered:
        files.append(("checkpoint", f"{rel(numbered[-1])} (last)"))
    best = sorted((d for d in run.checkpoints.rglob("best/*") if d.is_dir() and d.name.isdigit()), key=lambda d: int(d.name))
    if best:
        files.append(("best checkpoint", f"{rel(best[-1])} (mjxlab eval|export RUN --checkpoint best)"))
    export = summary.get("export") or {}
    for f in export.get("files", [export["model"]] if "model" in export else []):
        parity = export.get("max_abs_diff_mu_u")
        note = f" (JAX vs ONNX: max |mu_u diff| {parity:.1e})" if parity is not None and str(f) == str(export.get("model")) else ""
        files.append(("export", f"{rel(f)}{note}"))
    files.append(("metrics", "metrics.jsonl (format: docs/run_directory.md), tb/ (tensorboard --logdir RUN/tb)"))
    files.append(("summary", "summary.json (all of the above figures)"))
    return files


def cmd_eval(args: argparse.Namespace) -> int:
    return _run_request(args, "eval")


def cmd_export(args: argparse.Namespace) -> int:
    return _run_request(args, "export")


def _run_request(args: argparse.Namespace, command: str) -> int:
    """`mjxlab eval|export RUN [options]`: the options are those of the run's job (its request)."""
    from mjxlab import jobs
    from mjxlab.run.rundir import RunDir

    if args.general_help or args.run is None:
        print(REQUEST_HELP[command])
        return 0 if args.general_help else 2
    import_mjx_quietly()  # the run's job imports MJX
    run = RunDir.open(_run_dir_of(args.run))
    task = run.load_config().task
    request_cls = jobs.eval_request_class(task) if command == "eval" else jobs.export_request_class(task)
    what = f"{task} {command}"
    if any(o in ("-h", "--help") for o in args.options):
        print(jobs.request_help(request_cls, f"{command} {args.run}"))
        return 0
    preset = {"checkpoint": _checkpoint_of(args.run)} if _checkpoint_of(args.run) else {}
    request = jobs.build_request(request_cls, args.options, what, preset)
    result = jobs.evaluate(run, request) if command == "eval" else jobs.export(run, request)
    if command == "eval" and result.get("eval_dir"):  # the job printed its figures and folder
        print(f"summary: {Path(result['eval_dir']) / 'summary.json'}")
    elif command == "export" and result.get("files"):  # the exporter printed its stages
        print("written:\n" + "\n".join(f"  {f}" for f in result["files"]))
    else:
        print(json.dumps(result, indent=1, default=str))
    return 0


def shipped_configs() -> list[Path]:
    """The YAML configs under ./configs and the repository's configs/ (an editable install)."""
    roots = [Path.cwd() / "configs", Path(__file__).resolve().parents[1] / "configs"]
    seen: dict[Path, Path] = {}
    for root in roots:
        if root.is_dir():
            for f in sorted(root.rglob("*.yaml")):
                seen.setdefault(f.resolve(), f)
    return list(seen.values())


def cmd_configs(args: argparse.Namespace) -> int:
    """`mjxlab configs`: each shipped config with its task and the first line of its comment."""
    found = shipped_configs()
    if not found:
        print("no configs/ folder here or beside the mjxlab sources; a config is any YAML file with a `task:` key")
        return 1
    rows = []
    for f in found:
        text = f.read_text()
        task = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("task:")), "")
        comment = next((line.lstrip("# ").strip() for line in text.splitlines() if line.startswith("#")), "")
        try:
            shown = f.relative_to(Path.cwd())
        except ValueError:
            shown = f
        rows.append((str(shown), task or "(experiment)", comment))
    width = max(len(r[0]) for r in rows)
    for name, task, comment in rows:
        print(f"{name:<{width}}  {task:<14}  {comment}")
    print("\nmjxlab train CONFIG [--show]: train one (--show: print it resolved, every valid key, and stop); "
          "override any key as key=value.\n(experiment): `mjxlab experiment NAME CONFIG`.")
    return 0


REQUEST_HELP = {
    "eval": "usage: mjxlab eval RUN_OR_CKPT [options]\n\nEvaluate a run (or one of its checkpoints). The options are "
            "the run's job's:\n`mjxlab eval RUN --help` lists them (e.g. lane_keeping: --track, --seeds, --video/--no-video, "
            "--checkpoint).",
    "export": "usage: mjxlab export RUN_OR_CKPT --out FILE [options]\n\nExport a run's policy with its parity report. The "
              "options are the run's exporter's:\n`mjxlab export RUN --help` lists them (e.g. lane_keeping: --out, --opset, "
              "--quantize, --checkpoint).",
}


def _run_dir_of(path: str) -> Path:
    """A run directory, or a checkpoint inside one (runs/x/checkpoints/1200 -> runs/x)."""
    p = Path(path)
    for candidate in [p, *p.parents]:
        if (candidate / "config.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"{path} is neither a run directory nor a checkpoint inside one (no config.yaml found above it)")


def _checkpoint_of(path: str) -> str | None:
    """The checkpoint a path names: runs/x/checkpoints[/<phase>]/1200 -> "1200", .../best/N -> "best"."""
    p = Path(path)
    if not p.name.isdigit() or "checkpoints" not in p.parts:
        return None
    return "best" if p.parent.name == "best" else p.name


def cmd_sweep(args: argparse.Namespace) -> int:
    from mjxlab.run import sweep

    if args.summarise:
        if args.items or args.seeds:
            raise config_lib.ConfigError("--summarise takes run directories or folders, not a config or --seeds")
        table = sweep.summarise(args.summarise, out=Path(args.out) if args.out else None, metric=args.metric)
        print(table["markdown"])
        print("written: " + ", ".join(table["files"]))
        return 0
    if not args.seeds:
        raise config_lib.ConfigError("give --seeds, e.g. `mjxlab sweep configs/lane_keeping_quick.yaml --seeds 0-4` (or --summarise RUN_DIRS)")
    if args.launcher == "local":  # one program: seeds vmapped, spread over the devices
        args.resume = None
        return cmd_train(args)
    path, overrides = _split_config_and_overrides(args.items)
    if path is None:
        raise config_lib.ConfigError("give a config file, e.g. `mjxlab sweep configs/lane_keeping.yaml --seeds 0-7 --launcher slurm`")
    cfg = config_lib.load_config(path, overrides)
    seeds = parse_seeds(args.seeds, consecutive=args.seeds_per_job > 1)
    extra = dict(_split_key_value(item, "--slurm-param") for item in args.slurm_param)
    options = sweep.JobOptions(timeout_min=args.time_min, gpus_per_job=args.gpus_per_job, cpus_per_job=args.cpus_per_job,
                               partition=args.partition, max_parallel=args.max_parallel, extra=extra)
    wait = args.wait or args.launcher == "submitit-local"  # local jobs are this process's children
    record = sweep.launch(cfg, seeds, args.launcher, args.runs, args.name or Path(path).stem, args.seeds_per_job, options, wait=wait)
    print(f"sweep directory: {record['sweep_dir']} ({len(record['jobs'])} jobs, {args.launcher})")
    for job in record["jobs"]:
        print(f"  job {job['job_id']}: seeds {job['seeds']} -> {job['run_dir']}")
    if record.get("failed"):
        print("failed jobs:\n  " + "\n  ".join(record["failed"]), file=sys.stderr)
        return 1
    print(f"summary: {record['summarise']}" if wait else f"when they finish: {record['summarise']}")
    return 0


def _split_key_value(item: str, flag: str) -> tuple[str, object]:
    if "=" not in item:
        raise config_lib.ConfigError(f"{flag} {item!r}: expected KEY=VALUE, e.g. {flag} slurm_account=myproject")
    key, value = item.split("=", 1)
    try:
        return key, int(value)
    except ValueError:
        return key, value


def cmd_bench(args: argparse.Namespace) -> int:
    import_mjx_quietly()
    return int(registry.benchmark(args.name).main([args.name, *args.rest]) or 0)


def cmd_experiment(args: argparse.Namespace) -> int:
    from mjxlab.run.rundir import RunDir

    import_mjx_quietly()
    module = registry.experiment(args.name)
    path, overrides = _split_config_and_overrides(args.items)
    values = config_lib.read_yaml(path) if path else {}
    values.pop("task", None)
    cfg = config_lib.build(module.Config, values, overrides)
    out = RunDir.create(args.results, args.name, cfg)
    print(f"results directory: {out.path}")
    started = time.time()
    metrics = module.run(cfg, out.path)
    metrics = {**metrics, "wall_clock_s": time.time() - started}
    (out.path / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    print(json.dumps(metrics, indent=1, default=str))
    return 0


SWEEP_HELP = """Train several seeds of one config, or summarise finished runs.

launchers:
  local           (default) one program on this machine: seeds vmapped, spread over the devices
                  (loop.devices), one run directory for the sweep
  slurm           a SLURM job array through submitit: one run directory per job inside
                  <runs>/<name>-sweep-<timestamp>/, each job `mjxlab train --resume RUN_DIR`, so a
                  preempted or timed-out job is requeued and resumes from its last checkpoint
  submitit-local  the same job array as processes on this machine (testing, CPU boxes); waits

  mjxlab sweep configs/lane_keeping.yaml --seeds 0-31 --launcher slurm --partition gpu --gpus-per-job 1
  mjxlab sweep --summarise runs/lane_keeping-sweep-20261214-120000 runs/other-run-dir"""


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mjxlab", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train a job from a config file (`mjxlab configs` lists them)",
                       epilog="configs that ship: `mjxlab configs`; the resolved config and its valid keys: `mjxlab train CONFIG --show`")
    p.add_argument("items", nargs="*", help="CONFIG.yaml then key=value overrides")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its last checkpoint")
    p.add_argument("--runs", default="runs", help="where run directories go (default: runs/)")
    p.add_argument("--name", help="run directory prefix (default: the config file's name)")
    p.add_argument("--seeds", help=argparse.SUPPRESS)
    p.add_argument("--show", action="store_true", help="print the resolved config (every valid key, defaults included) and exit")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("configs", help="list the configs that ship (mjxlab train CONFIG --show: one resolved)")
    p.set_defaults(func=cmd_configs)

    for command, help_text in (("eval", "evaluate a run (every trained seed); `mjxlab eval RUN --help`: its options"),
                               ("export", "export a trained policy with its parity report; `mjxlab export RUN --help`")):
        p = sub.add_parser(command, help=help_text, add_help=False)
        p.add_argument("-h", "--help", action="store_true", dest="general_help")
        p.add_argument("run", metavar="RUN_OR_CKPT", nargs="?")
        p.add_argument("options", nargs=argparse.REMAINDER, help="the job's options")
        p.set_defaults(func=cmd_eval if command == "eval" else cmd_export)

    p = sub.add_parser("sweep", help="train seeds in one vmapped program, or as a job array; summarise runs",
                       description=SWEEP_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("items", nargs="*", help="CONFIG.yaml then key=value overrides")
    p.add_argument("--seeds", help="seeds, e.g. 0-4 (consecutive for --launcher local), or 1,5,9 for a job array")
    p.add_argument("--runs", default="runs")
    p.add_argument("--name")
    p.add_argument("--launcher", choices=["local", "slurm", "submitit-local"], default="local")
    p.add_argument("--seeds-per-job", type=int, default=1, help="job launchers: consecutive seeds vmapped in each job")
    p.add_argument("--partition", help="SLURM partition")
    p.add_argument("--gpus-per-job", type=int, default=1, help="SLURM: GPUs per job (the job's loop.devices=0 uses them all)")
    p.add_argument("--cpus-per-job", type=int, default=8)
    p.add_argument("--time-min", type=int, default=240, help="job time limit; a job that reaches it is requeued and resumes")
    p.add_argument("--max-parallel", type=int, default=256, help="jobs of the array running at once")
    p.add_argument("--slurm-param", action="append", default=[], metavar="KEY=VALUE",
                   help="more submitit parameters, e.g. slurm_account=x, slurm_qos=y, slurm_constraint=h100")
    p.add_argument("--wait", action="store_true", help="slurm: wait for every job to finish")
    p.add_argument("--summarise", "--summarize", nargs="+", metavar="RUN", help="run directories, folders of them or globs: one table + plot")
    p.add_argument("--out", help="--summarise: where summary.{md,csv,json,png} go (default: the runs' common folder)")
    p.add_argument("--metric", default="eval/progress_median", help="--summarise: the curve plotted and tabled")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("bench", help="run a named benchmark")
    p.add_argument("name")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("experiment", help="run a named experiment")
    p.add_argument("name")
    p.add_argument("items", nargs="*", help="[CONFIG.yaml] then key=value overrides")
    p.add_argument("--results", default="results")
    p.set_defaults(func=cmd_experiment)

    for name, command in registry.COMMANDS.items():  # run by `main` before this parser; listed here for --help
        sub.add_parser(name, help=command.help, add_help=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if hasattr(sys.stdout, "reconfigure"):  # a pipe (tee, nohup, CI, SLURM) gets each line as it is printed
        sys.stdout.reconfigure(line_buffering=True)
    try:
        if argv and argv[0] in registry.COMMANDS:  # a task's command parses its own arguments
            import_mjx_quietly()
            return int(registry.command(argv[0]).main(argv[1:]) or 0)
        args = build_parser().parse_args(argv)
        return args.func(args)
    except config_lib.ConfigError as err:
        print(f"mjxlab: config error: {err}", file=sys.stderr)
        return 2
    except FileNotFoundError as err:
        print(f"mjxlab: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # the host loop has saved and said where to resume, where it had started
        print("mjxlab: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - NonFiniteError and friends: one clear line, then the traceback
        from mjxlab.run.loop import NonFiniteError

        if isinstance(err, NonFiniteError):
            print(f"mjxlab: {err}", file=sys.stderr)
            return 3
        raise


if __name__ == "__main__":
    sys.exit(main())

"""`mjxlab` command line: train, eval, export, sweep, bench, experiment.

    mjxlab train configs/lane_keeping_quick.yaml [key=value ...]
    mjxlab train --resume runs/lane_keeping_quick-20261214-120000
    mjxlab eval RUN_DIR [--track FILE] [--seeds N]
    mjxlab export RUN_DIR --out policy.onnx [--opset 17] [--quantize int8]
    mjxlab sweep configs/lane_keeping.yaml --seeds 0-4 [key=value ...] [--launcher local|slurm|submitit-local]
    mjxlab sweep --summarise RUN_DIRS_OR_FOLDERS ...
    mjxlab bench NAME [args]
    mjxlab experiment NAME [CONFIG] [key=value ...]
    mjxlab query [--scene-seed S] QUESTION [ARGS ...]   (e.g. `mjxlab query --scene-seed 3 grasp_band 0`)
"""

from __future__ import annotations

import argparse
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


def cmd_train(args: argparse.Namespace) -> int:
    from mjxlab import parallel
    from mjxlab.run.rundir import RunDir

    parallel.initialize_distributed()  # several hosts, when the environment says so (docs/multi_gpu.md)
    if args.resume:
        run = RunDir.open(args.resume)
        cfg = run.load_config()
        if args.items:
            raise config_lib.ConfigError("--resume takes no config or overrides: a run resumes with the config it was started with")
    else:
        path, overrides = _split_config_and_overrides(args.items)
        if path is None:
            raise config_lib.ConfigError("give a config file, e.g. `mjxlab train configs/lane_keeping_quick.yaml`")
        cfg = config_lib.load_config(path, overrides)
        if args.seeds:
            seeds = parse_seeds(args.seeds)
            cfg = config_lib.build(type(cfg), config_lib.to_dict(cfg), [f"loop.seed={seeds[0]}", f"loop.num_seeds={len(seeds)}"])
        created = RunDir.create(args.runs, args.name or Path(path).stem, cfg) if parallel.is_primary() else None
        run = RunDir.open(parallel.agree_on_path(created.path if created else None))
    print(f"run directory: {run.path}")
    job = registry.job(cfg.task)
    summary = job.train(cfg, run, resume=bool(args.resume))
    print(json.dumps(_headline(summary), indent=1, default=str))
    return 0


def _headline(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if not isinstance(v, (list, dict))} | (
        {"final_eval": {k: v for k, v in summary["final_eval"].items() if not isinstance(v, list)}} if "final_eval" in summary else {}
    )


def cmd_eval(args: argparse.Namespace) -> int:
    from mjxlab.run.rundir import RunDir

    run = RunDir.open(_run_dir_of(args.run))
    cfg = run.load_config()
    summary = registry.job(cfg.task).evaluate(run, track=args.track, seeds=args.seeds, video=not args.no_video)
    print(json.dumps(summary, indent=1, default=str))
    return 0


def _run_dir_of(path: str) -> Path:
    """A run directory, or a checkpoint inside one (runs/x/checkpoints/1200 -> runs/x)."""
    p = Path(path)
    for candidate in [p, *p.parents]:
        if (candidate / "config.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"{path} is neither a run directory nor a checkpoint inside one (no config.yaml found above it)")


def cmd_export(args: argparse.Namespace) -> int:
    from mjxlab.run.rundir import RunDir

    run = RunDir.open(_run_dir_of(args.run))
    cfg = run.load_config()
    module = registry.exporter(cfg.task)
    report = module.export_run(run, out=Path(args.out), opset=args.opset, quantize=args.quantize, checkpoint=_checkpoint_step(args.run))
    print(json.dumps(report, indent=1, default=str))
    return 0


def _checkpoint_step(path: str) -> int | None:
    p = Path(path)
    return int(p.name) if p.name.isdigit() and p.parent.name == "checkpoints" else None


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
    return int(registry.benchmark(args.name).main([args.name, *args.rest]) or 0)


def cmd_experiment(args: argparse.Namespace) -> int:
    from mjxlab.run.rundir import RunDir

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


QUERY_HELP = """Ask the ground-truth query API (tasks/field_graph/query.py) about a sampled tabletop scene.

questions (objects are scene slots, -1 is the table; points are world metres):
  scene                        list the objects (shape, material, size, pose, mass, support)
  sdf X Y Z                    signed distance to the nearest object
  normal X Y Z                 outward surface normal of the nearest object
  material X Y Z [DX DY DZ]    material there (along direction D if given)
  grasp_band I                 F_min = m g / (2 mu), F_max = F_crush
  support_chain I              I -> ... -> table (-1), from the MJX contacts
  contact_response A B [N]     max static friction mu N and Hertz / flat-punch deformation
  what_if_remove I             remove I, step MJX, report which objects fall

The scene is sampled from --scene-seed and settled in MJX first (tens of seconds of compilation
on CPU); --settle-steps 0 skips MJX and uses the generator's poses and support tree."""


def cmd_query(args: argparse.Namespace) -> int:
    from mjxlab.tasks.field_graph import query
    from mjxlab.tasks.tabletop import scenes

    cfg = scenes.SceneConfig(max_objects=args.max_objects, min_objects=min(args.min_objects, args.max_objects),
                             stack_prob=args.stack_prob, settle_steps=args.settle_steps)
    try:
        answer = query.answer_cli(args.question, [float(a) for a in args.args], args.scene_seed, cfg)
    except ValueError as err:
        raise config_lib.ConfigError(str(err)) from None
    print(json.dumps(answer, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mjxlab", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train a job from a config file")
    p.add_argument("items", nargs="*", help="CONFIG.yaml then key=value overrides")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its last checkpoint")
    p.add_argument("--runs", default="runs", help="where run directories go (default: runs/)")
    p.add_argument("--name", help="run directory prefix (default: the config file's name)")
    p.add_argument("--seeds", help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a run (every trained seed)")
    p.add_argument("run", metavar="RUN_OR_CKPT")
    p.add_argument("--track", help="evaluate on another track file")
    p.add_argument("--seeds", type=int, help="repeats of the spawn catalogue")
    p.add_argument("--no-video", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("export", help="export a trained policy to ONNX with its parity report")
    p.add_argument("run", metavar="RUN_OR_CKPT")
    p.add_argument("--out", required=True)
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--quantize", choices=["int8"], default=None)
    p.set_defaults(func=cmd_export)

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

    p = sub.add_parser("query", help="ask physical questions about a tabletop scene (JSON answers)",
                       description=QUERY_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("question", choices=["scene", "sdf", "normal", "material", "grasp_band", "support_chain",
                                         "contact_response", "what_if_remove"])
    p.add_argument("args", nargs="*", help="the question's numbers (see above)")
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--max-objects", type=int, default=4)
    p.add_argument("--min-objects", type=int, default=2)
    p.add_argument("--stack-prob", type=float, default=0.7)
    p.add_argument("--settle-steps", type=int, default=60, help="MJX steps of 4 ms before answering (0: no MJX)")
    p.set_defaults(func=cmd_query)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except config_lib.ConfigError as err:
        print(f"mjxlab: config error: {err}", file=sys.stderr)
        return 2
    except FileNotFoundError as err:
        print(f"mjxlab: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as err:  # noqa: BLE001 - NonFiniteError and friends: one clear line, then the traceback
        from mjxlab.run.loop import NonFiniteError

        if isinstance(err, NonFiniteError):
            print(f"mjxlab: {err}", file=sys.stderr)
            return 3
        raise


if __name__ == "__main__":
    sys.exit(main())

"""The job interface: what `mjxlab train`, `eval` and `export` ask of a task family.

A job module (`registry.JOBS`, one per task family, in tasks/) provides

    Config                        frozen dataclass with a `task` field (the YAML file's `task:`)
    EvalRequest                   frozen dataclass: its fields are exactly the options of
                                  `mjxlab eval RUN` for this job (`checkpoint: str = "last"`:
                                  last | best | STEP, and the job's own)
    train(cfg, run, resume=False) -> dict     trains on the host loop (`mjxlab.run.loop.run_loop`)
    evaluate(run, request, state=None) -> dict
    tiny_overrides() -> list[str] (optional)  key=value overrides of `Config()` that make the
                                  smallest run exercising every part: tests/test_jobs.py trains,
                                  evaluates, exports and resumes every registered job with them

and a job that exports has an exporter module (`registry.EXPORTERS`, in export/) providing

    ExportRequest                 frozen dataclass: the options of `mjxlab export RUN`
                                  (`out`, `checkpoint`, the format's own: opset, quantize, ...)
    export(run, request) -> dict  the exported files' report
    on_finish(run, cfg) -> dict | None (optional)  the export `mjxlab train` makes at the end

The exporter sits in export/ because export depends on the task (export -> tasks -> mjxlab), never
the other way: a job module imports no exporter, and `train` below runs `on_finish` after it.

The CLI builds a request from the command line by its fields: a field `trials_per_zone: int` is
`--trials-per-zone N` (typed from the annotation; `X | None = None` means "the run's config"), a
bool field `video` is `--video/--no-video`, a field without a default is a required option. An
option the request lacks is refused by name, listing those it has.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Sequence

from mjxlab import config as config_lib
from mjxlab import parallel, registry
from mjxlab.errors import ConfigError
from mjxlab.run.rundir import RunDir


def option(default: Any = dataclasses.MISSING, help: str = "") -> Any:
    """A request field with its `--help` line: `opset: int = option(17, "ONNX opset")`; no default: required."""
    return dataclasses.field(default=default, metadata={"help": help})


def overrides_request(name: str, config_cls: type, doc: str, module: str) -> type:
    """An EvalRequest made of `checkpoint` and every field of the job's eval config `config_cls`, each
    `X | None = None`: an option left out keeps the run's value (`apply_overrides`)."""
    hints = typing.get_type_hints(config_cls)
    fields = [("checkpoint", str, option("last", "last, best or a step number"))]
    fields += [(f.name, hints[f.name] | None, option(None, f"eval.{f.name}")) for f in dataclasses.fields(config_cls)]
    cls = dataclasses.make_dataclass(name, fields, frozen=True)
    cls.__module__, cls.__doc__ = module, doc  # where it is defined, for pickling and reprs
    return cls


def apply_overrides(config: Any, request: Any) -> Any:
    """`config` (a frozen dataclass) with the request's set fields of the same names."""
    names = {f.name for f in dataclasses.fields(config)}
    given = {k: v for k, v in dataclasses.asdict(request).items() if k in names and v is not None}
    return dataclasses.replace(config, **given)


# ----------------------------------------------------------------------------- requests <-> options


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _value_type(hint: Any) -> tuple[type, bool]:
    """(element type, is a tuple) of a field annotation: int, `int | None`, `tuple[str, ...]`."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        (hint,) = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is tuple:
        return typing.get_args(hint)[0], True
    return hint, False


def request_parser(request_cls: type, prog: str, description: str = "") -> argparse.ArgumentParser:
    """An argparse parser of `request_cls`'s fields; options left out stay unset (the field's default)."""
    parser = argparse.ArgumentParser(prog=prog, description=description or (request_cls.__doc__ or "").strip(),
                                     allow_abbrev=False, exit_on_error=False, argument_default=argparse.SUPPRESS)
    hints = typing.get_type_hints(request_cls)
    for f in dataclasses.fields(request_cls):
        kind, many = _value_type(hints[f.name])
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        shown = "required" if required else "default: the run's config" if f.default is None else f"default: {f.default!r}"
        help_text = f"{f.metadata.get('help', '')} ({shown})".strip()
        if kind is bool:
            parser.add_argument(flag(f.name), dest=f.name, action=argparse.BooleanOptionalAction, help=help_text)
        else:
            parser.add_argument(flag(f.name), dest=f.name, type=kind, nargs="+" if many else None, help=help_text,
                                metavar=kind.__name__.upper())
    return parser


def build_request(request_cls: type, argv: Sequence[str], what: str, preset: dict | None = None) -> Any:
    """`request_cls` from command-line options (`what` names the job and command in errors, e.g.
    "act_arm eval"); `preset` fills fields the options leave out (a checkpoint given as a path)."""
    parser = request_parser(request_cls, f"mjxlab {what}")
    flags = [flag(f.name) for f in dataclasses.fields(request_cls)]
    valid = f"it takes {', '.join(flags)}" if flags else "it takes no options"
    try:
        parsed, extra = parser.parse_known_args(list(argv))
    except argparse.ArgumentError as err:
        raise ConfigError(f"{what}: {err}") from None
    if extra:
        bad = extra[0]
        raise ConfigError(f"{what} takes no {bad.split('=')[0]}; {valid}" if bad.startswith("-") else f"{what}: unexpected argument {bad!r}; {valid}")
    values = {**(preset or {}), **vars(parsed)}
    hints = typing.get_type_hints(request_cls)
    values = {k: tuple(v) if _value_type(hints[k])[1] and isinstance(v, list) else v for k, v in values.items()}
    missing = [flag(f.name) for f in dataclasses.fields(request_cls)
               if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and f.name not in values]
    if missing:
        raise ConfigError(f"{what} needs {', '.join(missing)}")
    return request_cls(**values)


def request_help(request_cls: type, what: str) -> str:
    return request_parser(request_cls, f"mjxlab {what}").format_help()


# ----------------------------------------------------------------------------- the jobs of a run


def eval_request_class(task: str) -> type:
    return registry.job(task).EvalRequest


def export_request_class(task: str) -> type:
    """The task's ExportRequest; a ConfigError for a task that exports nothing."""
    exporter = registry.exporter_or_none(task)
    if exporter is None:
        exporting = ", ".join(sorted(registry.EXPORTERS)) or "none"
        raise ConfigError(f"{task} runs export nothing (no exporter is registered for it); tasks that export: {exporting}")
    return exporter.ExportRequest


def train(cfg: Any, run: RunDir, resume: bool = False) -> dict:
    """`mjxlab train`: the job's training, then its exporter's `on_finish` export, then summary.json."""
    summary = registry.job(cfg.task).train(cfg, run, resume=resume)
    if not parallel.is_primary():
        return summary
    exporter = registry.exporter_or_none(cfg.task)
    # a job's train may still export by itself (its summary then has "export"): not twice
    if exporter is not None and hasattr(exporter, "on_finish") and "export" not in summary:
        report = exporter.on_finish(run, cfg)
        if report is not None:
            summary["export"] = report
    (run.path / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def resume(run_dir: str | Path) -> dict:
    """`mjxlab train --resume RUN_DIR`: continue a run with the config it was started with."""
    parallel.initialize_distributed()
    run = RunDir.open(run_dir)
    return train(run.load_config(), run, resume=True)


def evaluate(run: RunDir, request: Any) -> dict:
    return registry.job(run.load_config().task).evaluate(run, request)


def export(run: RunDir, request: Any) -> dict:
    return registry.exporter(run.load_config().task).export(run, request)


def tiny_config(task: str) -> Any | None:
    """The job's smallest config (`tiny_overrides()` on its `Config()` defaults), None without the hook."""
    module = registry.job(task)
    if not hasattr(module, "tiny_overrides"):
        return None
    return config_lib.build(module.Config, {"task": task}, module.tiny_overrides())

"""Where the CLI finds jobs, exporters, experiments, benchmarks and commands, by name.

The framework imports no task: every table maps a name to a module path, imported only when
that name is used. What each kind of module provides:

* job (one per task family): `Config`, `EvalRequest`, `train`, `evaluate` (`mjxlab.jobs`);
* exporter (export/, per job that exports): `ExportRequest`, `export(run, request)`, and
  optionally `on_finish(run, cfg)`, the export `mjxlab train` makes at the end (`mjxlab.jobs`);
* experiment: `Config` and `run(cfg, out_dir) -> dict`;
* benchmark and command: `main(argv) -> int` (`mjxlab bench NAME ...`, `mjxlab NAME ...`).
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import NamedTuple

from mjxlab.errors import ConfigError

JOBS: dict[str, str] = {
    "lane_keeping": "mjxlab.tasks.lane_keeping.job",
    "ppo": "mjxlab.tasks.ppo.job",
    "act_arm": "mjxlab.tasks.arm.job",
    "field_graph": "mjxlab.tasks.field_graph.job",
}

EXPORTERS: dict[str, str] = {
    "lane_keeping": "mjxlab.export.lane",
    "act_arm": "mjxlab.export.act",
}

EXPERIMENTS: dict[str, str] = {
    "push_pair": "mjxlab.tasks.tabletop.experiments.push_pair",
    "material_grid": "mjxlab.tasks.tabletop.experiments.material_grid",
    "grasp": "mjxlab.tasks.tabletop.experiments.grasp",
    "push_benchmark": "mjxlab.tasks.tabletop.experiments.push_benchmark",
    "neural_field": "mjxlab.tasks.field_graph.experiments.neural_field",
}

BENCHMARKS: dict[str, str] = {
    "lane_env": "mjxlab.tasks.lane_keeping.bench",
    "lane_ppo": "mjxlab.tasks.lane_keeping.bench",
    "lane_brax": "mjxlab.tasks.lane_keeping.bench",
}


class Command(NamedTuple):
    module: str
    help: str  # one line for `mjxlab --help`, shown without importing the module


COMMANDS: dict[str, Command] = {
    "query": Command("mjxlab.tasks.field_graph.query_cli", "ask physical questions about a tabletop scene (JSON answers)"),
}


def _lookup(table: dict[str, str], kind: str, name: str) -> ModuleType:
    if name not in table:
        raise ConfigError(f"unknown {kind} {name!r}; available: {', '.join(sorted(table)) or '(none)'}")
    return importlib.import_module(table[name])


def task_names() -> list[str]:
    return sorted(JOBS)


def job(name: str) -> ModuleType:
    return _lookup(JOBS, "task", name)


def task_config(name: str) -> type:
    return job(name).Config


def exporter(task: str) -> ModuleType:
    return _lookup(EXPORTERS, "exporter for task", task)


def exporter_or_none(task: str) -> ModuleType | None:
    """The task's exporter module, or None for a task that exports nothing."""
    return exporter(task) if task in EXPORTERS else None


def experiment(name: str) -> ModuleType:
    return _lookup(EXPERIMENTS, "experiment", name)


def benchmark(name: str) -> ModuleType:
    return _lookup(BENCHMARKS, "benchmark", name)


def command(name: str) -> ModuleType:
    return _lookup({k: c.module for k, c in COMMANDS.items()}, "command", name)

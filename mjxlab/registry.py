"""Where the CLI finds jobs, experiments and benchmarks, by name, imported only when used.

A job module (one per task family) provides `Config` (a frozen dataclass with a `task` field),
`train(cfg, run_dir, resume=False)` and `evaluate(run_dir, **options)`. An experiment module
provides `Config` and `run(cfg, out_dir) -> dict`. A benchmark module provides `main(argv)`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

JOBS: dict[str, str] = {
    "lane_keeping": "mjxlab.tasks.lane_keeping.job",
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


def _lookup(table: dict[str, str], kind: str, name: str) -> ModuleType:
    if name not in table:
        from mjxlab.config import ConfigError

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


def experiment(name: str) -> ModuleType:
    return _lookup(EXPERIMENTS, "experiment", name)


def benchmark(name: str) -> ModuleType:
    return _lookup(BENCHMARKS, "benchmark", name)

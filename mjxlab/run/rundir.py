"""The run directory: everything a run leaves behind, in one folder that can be resumed.

    runs/<config>-<timestamp>/
        config.yaml      resolved config (what actually ran)
        metrics.jsonl    one JSON object per log step, flushed as written
        tb/              TensorBoard events
        checkpoints/     orbax checkpoints (resumable)
        eval/            evaluation json + png
        export/          ONNX + parity report
        plots/           learning curves
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from mjxlab import config as config_lib
from mjxlab import registry


@dataclass
class RunDir:
    path: Path

    @classmethod
    def create(cls, root: str | Path, name: str, cfg: Any, stamp: bool = True) -> "RunDir":
        """`root/name-<timestamp>` (`root/name` with stamp=False, e.g. inside a sweep's folder)."""
        stem = f"{name}-{time.strftime('%Y%m%d-%H%M%S')}" if stamp else name
        path = Path(root) / stem
        suffix = 1
        while path.exists():
            path = Path(root) / f"{stem}-{suffix}"
            suffix += 1
        for sub in ("checkpoints", "eval", "export", "plots", "tb"):
            (path / sub).mkdir(parents=True, exist_ok=True)
        (path / "config.yaml").write_text(config_lib.to_yaml(cfg))
        return cls(path)

    @classmethod
    def open(cls, path: str | Path) -> "RunDir":
        path = Path(path)
        if not (path / "config.yaml").is_file():
            raise FileNotFoundError(
                f"{path} is not a run directory (no config.yaml); pass a folder made by `mjxlab train`, e.g. runs/lane_keeping_quick-20261214-120000"
            )
        return cls(path)

    def load_config(self) -> Any:
        data = yaml.safe_load((self.path / "config.yaml").read_text())
        return config_lib.build(registry.task_config(data["task"]), data)

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def eval(self) -> Path:
        return self.path / "eval"

    @property
    def export(self) -> Path:
        return self.path / "export"

    @property
    def plots(self) -> Path:
        return self.path / "plots"

    @property
    def metrics_file(self) -> Path:
        return self.path / "metrics.jsonl"

    def read_metrics(self) -> list[dict]:
        return read_jsonl(self.metrics_file)

    def truncate_metrics(self, key: str, after: int, phase: str = "") -> None:
        """Drop the rows of `phase` ("" = rows without one) whose `key` is past `after`: a resumed
        loop redoes them. Rows of other phases stay. Atomic."""
        rows = [r for r in self.read_metrics() if r.get("phase", "") != phase or r.get(key, after) <= after]
        tmp = self.metrics_file.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
        tmp.replace(self.metrics_file)


def read_jsonl(path: Path) -> list[dict]:
    """Rows of a JSONL file; a torn last line (a crash mid-write) is skipped, not fatal."""
    rows = []
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _plain(value: Any) -> Any:
    """A JSON value: numbers as float, NaN/Inf as null (JSON has no NaN), lists element-wise."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (str, bool)) or value is None:
        return value
    try:
        value = float(value)
    except (TypeError, ValueError):
        return value
    return value if math.isfinite(value) else None


class MetricsLogger:
    """Appends metrics to metrics.jsonl (flushed per row) and TensorBoard.

    Each row carries its step under the job's step unit (`env_steps`, `optimizer_steps`, ...),
    the x axis of the TensorBoard scalars. `enabled=False` (every process but the first of a
    multi-host run) writes nothing.
    """

    def __init__(self, run: RunDir, step_unit: str = "env_steps", enabled: bool = True):
        from tensorboardX import SummaryWriter

        self.step_unit = step_unit
        self.enabled = enabled
        if enabled:
            self._file = open(run.metrics_file, "a", buffering=1)
            self._tb = SummaryWriter(str(run.path / "tb"), flush_secs=10)

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        if not self.enabled:
            return
        row = {self.step_unit: int(step), **{k: _plain(v) for k, v in metrics.items()}}
        self._file.write(json.dumps(row) + "\n")
        for key, value in row.items():
            if key != self.step_unit and isinstance(value, float):
                self._tb.add_scalar(key, value, global_step=int(step))

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            self._tb.close()

"""What an EyeBot run records: the per-cycle telemetry row and the per-episode summary JSON.

The CSV itself is written by the shared ``mjxlab_deploy.telemetry.TelemetryWriter`` with
``TELEMETRY_COLUMNS``; the columns are described in ``deploy/README.md``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

TELEMETRY_COLUMNS = (
    "cycle", "episode", "step", "mode", "model", "t",
    "capture_ms", "preprocess_ms", "inference_ms", "actuation_ms", "io_ms", "work_ms",
    "period_ms", "jitter_ms", "overrun",
    "steer_cmd", "angle_deg", "u", "mu", "std", "value", "speed_mm_s",
    "psd_mm", "paused", "pause_reason", "progress",
)  # fmt: skip


@dataclass
class Cycle:
    """Stage times and outcome of one control cycle, as the loop measured them."""

    capture_s: float = 0.0
    preprocess_s: float = 0.0
    inference_s: float = 0.0
    actuation_s: float = 0.0
    io_s: float = 0.0
    psd_mm: int | None = None
    pause_reason: str = ""
    action: Any = None  # lane_policy.Action; None while paused
    speed: int = 0


def fmt(x: float | None, digits: int = 3) -> str:
    """Telemetry number; empty when undefined (paused cycles have no action)."""
    return "" if x is None else f"{x:.{digits}f}"


def cycle_row(
    c: Cycle,
    *,
    cycle: int,
    episode: int,
    step: int,
    mode: str,
    model: str,
    t: float,
    period_s: float | None,
    jitter_s: float,
    overrun: int,
    progress: float | None,
) -> dict[str, object]:
    """One ``TELEMETRY_COLUMNS`` row; ``period_s`` is None on an episode's first cycle."""
    a = c.action
    work = c.capture_s + c.preprocess_s + c.inference_s + c.actuation_s + c.io_s
    return {
        "cycle": cycle,
        "episode": episode,
        "step": step,
        "mode": mode,
        "model": model,
        "t": fmt(t, 6),
        "capture_ms": fmt(c.capture_s * 1e3),
        "preprocess_ms": fmt(c.preprocess_s * 1e3),
        "inference_ms": fmt(c.inference_s * 1e3),
        "actuation_ms": fmt(c.actuation_s * 1e3),
        "io_ms": fmt(c.io_s * 1e3),
        "work_ms": fmt(work * 1e3),
        "period_ms": "" if period_s is None else fmt(period_s * 1e3),
        "jitter_ms": fmt(jitter_s * 1e3),
        "overrun": overrun,
        "steer_cmd": 0 if a is None else a.steer_cmd,
        "angle_deg": "" if a is None else fmt(a.angle_deg, 4),
        "u": "" if a is None else fmt(a.u, 6),
        "mu": "" if a is None else fmt(a.mu, 6),
        "std": "" if a is None else fmt(a.std, 6),
        "value": "" if a is None else fmt(a.value, 6),
        "speed_mm_s": c.speed,
        "psd_mm": "" if c.psd_mm is None else c.psd_mm,
        "paused": int(bool(c.pause_reason)),
        "pause_reason": c.pause_reason,
        "progress": fmt(progress, 4),
    }


@dataclass
class EpisodeResult:
    """One episode as the operator (and CI) sees it."""

    episode: int
    mode: str
    model: str
    steps: int
    reason: str  # "budget" | "done" (simulator) | "aborted" (KEY4)
    progress: float | None
    paused_cycles: int
    overruns: int


def mean_progress(results: Sequence[EpisodeResult]) -> float | None:
    """Mean of the episodes' progress (None where no episode has one: the real robot)."""
    progress = [r.progress for r in results if r.progress is not None]
    return sum(progress) / len(progress) if progress else None


def write_summary(path: Path, results: Sequence[EpisodeResult], mode: str | None) -> None:
    """JSON of the episodes and the mean progress (what CI compares with ``mjxlab eval``)."""
    doc = {
        "episodes": [asdict(r) for r in results],
        "mean_progress": mean_progress(results),
        "mode": mode,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2))

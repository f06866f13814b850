"""Per-frame latency telemetry: seed 001's "where the time goes" table, measured every frame.

One CSV row per control frame (columns in ``COLUMNS``, times in milliseconds):

* ``capture_ms``: camera frame to JPEG bytes (on the Pi the camera encodes) plus joint state;
* ``encode_ms``: building the framed header + JPEG message;
* ``send_ms``: ``sendall`` on the client; ``transfer_ms``: the server's first to last byte of
  the message (the wire time the client cannot see);
* ``decode_ms``, ``inference_ms``, ``ensemble_ms``: server side (or local with ``--local``);
* ``reply_ms``: the rest of the wait for the reply (reply on the wire, scheduling);
* ``actuation_ms``: servo command; ``total_ms``: capture start to actuation end.

``status`` is ``ok``, ``hold`` (no reply in time: last safe pose re-sent), ``home`` (watchdog
gave up) or ``error`` (the server answered with an error: held like ``hold``).
``python -m mjxlab_deploy.arm.telemetry FILE.csv`` prints p50/p99 per stage.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .. import telemetry
from ..telemetry import read_rows
from . import NUM_JOINTS

STAGES = (
    "capture_ms", "encode_ms", "send_ms", "transfer_ms", "decode_ms", "inference_ms",
    "ensemble_ms", "reply_ms", "actuation_ms", "total_ms",
)
COMMANDS = tuple(f"cmd_{i}" for i in range(NUM_JOINTS))
COLUMNS = ("frame_id", "wall_time", "status", *STAGES, *COMMANDS)


class TelemetryWriter(telemetry.TelemetryWriter):
    """The shared per-cycle writer (``mjxlab_deploy.telemetry``) with the arm's ``COLUMNS``."""

    def __init__(self, path: str | Path) -> None:
        super().__init__(path, COLUMNS)


def summarize(rows: Sequence[Mapping[str, str]], status: str | None = "ok") -> dict[str, dict[str, float]]:
    """p50 / p99 / mean per stage over the rows with ``status`` (all rows if None)."""
    keep = [r for r in rows if status is None or r.get("status") == status]
    out: dict[str, dict[str, float]] = {}
    for col in STAGES:
        vals = np.array([float(r[col]) for r in keep if r.get(col) not in (None, "")], dtype=np.float64)
        if vals.size:
            out[col] = {
                "p50": float(np.percentile(vals, 50)),
                "p99": float(np.percentile(vals, 99)),
                "mean": float(vals.mean()),
                "n": float(vals.size),
            }
    return out


def achieved_rate_hz(rows: Sequence[Mapping[str, str]]) -> float:
    """Frames per second from the wall-clock stamps (NaN with fewer than two rows)."""
    t = [float(r["wall_time"]) for r in rows if r.get("wall_time")]
    if len(t) < 2 or t[-1] <= t[0]:
        return math.nan
    return (len(t) - 1) / (t[-1] - t[0])


def format_table(summary: Mapping[str, Mapping[str, float]]) -> str:
    lines = [f"{'stage':<14}{'p50 ms':>10}{'p99 ms':>10}{'mean ms':>10}"]
    for col, s in summary.items():
        lines.append(f"{col.removesuffix('_ms'):<14}{s['p50']:>10.2f}{s['p99']:>10.2f}{s['mean']:>10.2f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m mjxlab_deploy.arm.telemetry FILE.csv", file=sys.stderr)
        return 2
    rows = read_rows(args[0])
    print(format_table(summarize(rows)))
    print(f"frames {len(rows)}, rate {achieved_rate_hz(rows):.2f} Hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())

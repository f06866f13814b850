"""Small shared helpers for the tabletop experiments: files into the results directory, and figures
(`subplots`, matplotlib's `Figure` without pyplot: the caller's backend is left alone)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from mjxlab.run.plots import subplots


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, default=lambda x: np.asarray(x).tolist()))


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (float(v) if isinstance(v, (np.floating, np.integer)) else v) for k, v in r.items()})


def geomspace(lo: float, hi: float, n: int) -> np.ndarray:
    return np.geomspace(lo, hi, n) if n > 1 else np.array([lo])


__all__ = ["subplots", "write_json", "write_csv", "geomspace"]

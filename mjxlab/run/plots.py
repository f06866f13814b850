"""Learning curves from metrics.jsonl: progress vs env steps and vs wall-clock, and the losses.

`subplots` is the figure factory of every library plot (here, sweeps, task evaluations and
experiments): matplotlib's object-oriented `Figure`, which renders to files without pyplot, so
plotting never switches the backend of the session that calls it (a notebook keeps `inline`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mjxlab.run.rundir import RunDir, read_jsonl

CURVES = ("eval/progress_median", "train/progress", "eval/lap_completion_rate", "train/lap_complete")
DIAGNOSTICS = ("ppo/policy_loss", "ppo/value_loss", "ppo/approx_kl", "ppo/epochs", "ppo/std", "ppo/steer_limit_deg")


def _series(rows: list[dict], key: str, x_key: str):
    pts = [(r[x_key], r[key]) for r in rows if isinstance(r.get(key), (int, float)) and isinstance(r.get(x_key), (int, float))]
    return np.asarray(pts).T if pts else (np.array([]), np.array([]))


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None, **kwargs: Any):
    """`(fig, axes)` like `plt.subplots`, on a standalone `Figure` (no pyplot, no backend switch).

    Keyword arguments other than `figsize` go to `Figure.subplots` (`squeeze`, `sharey`, ...).
    Save with `fig.savefig(path, dpi=...)`; there is nothing to close, the figure is garbage once unreferenced."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def learning_curves(run: RunDir | Path, out: Path | None = None) -> list[Path]:
    """Write plots/learning_curves.png and plots/diagnostics.png; returns the paths."""
    run = run if isinstance(run, RunDir) else RunDir(Path(run))
    rows = read_jsonl(run.metrics_file)
    out = out or run.plots
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = subplots(1, 2, figsize=(11, 4))
    for ax, x_key, label in ((axes[0], "env_steps", "env steps"), (axes[1], "wall_clock_s", "wall-clock [s]")):
        for key in CURVES:
            x, y = _series(rows, key, x_key)
            if len(x):
                ax.plot(x, y, marker="." if key.startswith("eval") else None, label=key)
        ax.set_xlabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalised progress / rate")
    axes[0].legend(fontsize=8)
    fig.suptitle(run.path.name)
    fig.tight_layout()
    curves = out / "learning_curves.png"
    fig.savefig(curves, dpi=110)

    fig, axes = subplots(2, 3, figsize=(12, 6))
    for ax, key in zip(axes.ravel(), DIAGNOSTICS):
        x, y = _series(rows, key, "env_steps")
        ax.plot(x, y)
        ax.set_title(key, fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    diag = out / "diagnostics.png"
    fig.savefig(diag, dpi=110)
    return [curves, diag]

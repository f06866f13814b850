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

# (panel title, eval key drawn as points, training key drawn smoothed): one panel per quantity,
# so a 0/1 rate never hides a progress curve
PANELS = (("normalised progress", "eval/progress_median", "train/progress"),
          ("lap completion", "eval/lap_completion_rate", "train/lap_complete"),
          ("episode reward", "eval/episode_reward", "train/episode_return"))
DIAGNOSTICS = (("ppo/policy_loss", "policy loss"), ("ppo/value_loss", "value loss"), ("ppo/entropy", "entropy [nats]"),
               ("ppo/approx_kl", "approx. KL"), ("ppo/clip_frac", "clip fraction"), ("ppo/epochs", "epochs run (KL stop)"),
               ("ppo/std", "policy std (pre-tanh)"), ("train/steer_limit_deg", "steering limit [deg/s]"))
EMA = 0.9  # smoothing of the per-update training curves (the raw curve is drawn faint beneath)


def ema(y: np.ndarray, alpha: float = EMA) -> np.ndarray:
    """Exponential moving average, debiased at the start (as TensorBoard's smoothing)."""
    out, acc, weight = np.empty(len(y)), 0.0, 0.0
    for i, v in enumerate(y):
        acc, weight = alpha * acc + (1 - alpha) * v, alpha * weight + (1 - alpha)
        out[i] = acc / weight
    return out


def _series(rows: list[dict], key: str, x_key: str):
    pts = [(r[x_key], r[key]) for r in rows if isinstance(r.get(key), (int, float)) and isinstance(r.get(x_key), (int, float))]
    return np.asarray(pts).T if pts else (np.array([]), np.array([]))


def _resumes(rows: list[dict], x_key: str) -> list[float]:
    """Where the run was resumed, on the x axis `x_key` (the previous row's value: the checkpoint's)."""
    return [prev[x_key] for prev, row in zip(rows, rows[1:]) if "resumed_from" in row and isinstance(prev.get(x_key), (int, float))]


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None, **kwargs: Any):
    """`(fig, axes)` like `plt.subplots`, on a standalone `Figure` (no pyplot, no backend switch).

    Keyword arguments other than `figsize` go to `Figure.subplots` (`squeeze`, `sharey`, ...).
    Save with `fig.savefig(path, dpi=...)`; there is nothing to close, the figure is garbage once unreferenced."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def learning_curves(run: RunDir | Path, out: Path | None = None) -> list[Path]:
    """Write plots/learning_curves.png and plots/diagnostics.png; returns the paths.

    Learning curves: one row per quantity the run logged (progress, lap completion, episode
    reward), against env steps and wall-clock; evaluations as points (the deterministic policy),
    training episodes as an EMA over updates with the raw values faint. Diagnostics: PPO's losses,
    entropy, KL, clip fraction, epochs, std and the steering schedule against env steps.
    """
    run = run if isinstance(run, RunDir) else RunDir(Path(run))
    rows = read_jsonl(run.metrics_file)
    out = out or run.plots
    out.mkdir(parents=True, exist_ok=True)
    x_key = next((k for k in ("env_steps", "optimizer_steps", "samples") if any(k in r for r in rows)), "env_steps")
    panels = [p for p in PANELS if any(len(_series(rows, k, x_key)[0]) for k in p[1:])] or list(PANELS[:1])
    fig, axes = subplots(len(panels), 2, figsize=(12, 3.2 * len(panels) + 0.8), squeeze=False)
    for row_axes, (title, eval_key, train_key) in zip(axes, panels):
        for ax, x_name, x_label in ((row_axes[0], x_key, x_key.replace("_", " ")), (row_axes[1], "wall_clock_s", "wall-clock [s]")):
            x, y = _series(rows, train_key, x_name)
            if len(x):
                ax.plot(x, y, color="tab:blue", alpha=0.2, lw=0.8)
                ax.plot(x, ema(y), color="tab:blue", lw=1.6, label=f"{train_key} (training episodes, EMA {EMA})")
            x, y = _series(rows, eval_key, x_name)
            if len(x):
                ax.plot(x, y, "o", color="tab:red", ms=5, label=f"{eval_key} (deterministic evaluation)")
            for i, x_resumed in enumerate(_resumes(rows, x_name)):
                ax.axvline(x_resumed, color="grey", ls="--", lw=0.9,
                           label=None if i else "resumed: training episodes start afresh, the short ones end first")
            ax.set_xlabel(x_label)
            ax.set_ylabel(title)
            if "reward" not in title:
                ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
        handles, labels = row_axes[0].get_legend_handles_labels()
        if handles:  # beside the data, not on it
            row_axes[1].legend(handles, labels, fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    fig.suptitle(run.path.name)
    fig.tight_layout()
    curves = out / "learning_curves.png"
    fig.savefig(curves, dpi=110, bbox_inches="tight")

    shown = [(k, label) for k, label in DIAGNOSTICS if len(_series(rows, k, x_key)[0])] or list(DIAGNOSTICS[:1])
    cols = 4 if len(shown) > 6 else 3
    fig, axes = subplots(-(-len(shown) // cols), cols, figsize=(3.6 * cols, 3.0 * -(-len(shown) // cols)), squeeze=False)
    for ax, (key, label) in zip(axes.ravel(), shown):
        x, y = _series(rows, key, x_key)
        ax.plot(x, y, lw=1.0)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel(x_key.replace("_", " "))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(shown):]:
        ax.set_visible(False)
    fig.tight_layout()
    diag = out / "diagnostics.png"
    fig.savefig(diag, dpi=110)
    return [curves, diag]

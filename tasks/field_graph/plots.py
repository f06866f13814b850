"""Field-graph learning curves: plots/<phase>.png (training terms and held-out metrics) and plots/losses.png."""

from __future__ import annotations

from pathlib import Path

from mjxlab.run.plots import subplots
from mjxlab.run.rundir import RunDir

from .config import PHASE_METRICS, STEP_UNIT

def plot_phases(run: RunDir) -> list[Path]:
    """plots/<phase>.png (training terms and the phase's held-out metrics) and plots/losses.png."""
    rows = run.read_metrics()
    phases = list(dict.fromkeys(r["phase"] for r in rows if "phase" in r))
    paths = []
    run.plots.mkdir(exist_ok=True)
    for phase in phases:
        mine = [r for r in rows if r.get("phase") == phase]
        train_keys = sorted({k for r in mine for k in r if k.startswith(f"{phase}/") and "/eval/" not in k})
        relevant = PHASE_METRICS.get(phase)  # every metric is logged; a staged phase's plot shows its own
        eval_keys = sorted({k for r in mine for k in r if k.startswith(f"{phase}/eval/")
                            and (relevant is None or k.rsplit("/", 1)[-1] in relevant)})
        fig, axes = subplots(1, 2, figsize=(12, 4))
        for ax, keys, title in ((axes[0], train_keys, "training"), (axes[1], eval_keys, "held-out")):
            for key in keys:
                pts = [(r[STEP_UNIT], r[key]) for r in mine if isinstance(r.get(key), (int, float))]
                if pts:
                    x, y = zip(*pts)
                    ax.plot(x, y, marker="." if len(x) < 20 else None, label=key.split("/")[-1])
            ax.set_title(f"{phase}: {title}")
            ax.set_xlabel("optimiser steps (all phases)")
            ax.grid(alpha=0.3)
            if keys:
                ax.legend(fontsize=7)
        fig.tight_layout()
        path = run.plots / f"{phase}.png"
        fig.savefig(path, dpi=100)
        paths.append(path)
    fig, ax = subplots(figsize=(8, 4))
    for phase in phases:
        pts = [(r[STEP_UNIT], r[f"{phase}/loss"]) for r in rows if isinstance(r.get(f"{phase}/loss"), (int, float))]
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, label=phase)
    ax.set_xlabel("optimiser steps (all phases)")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = run.plots / "losses.png"
    fig.savefig(path, dpi=100)
    return [*paths, path]

"""Experiment C, the grasp band: closed-form safe grip range checked against an MJX grasp-and-lift.

For each material's cube the structured state gives F_min = m g / (2 mu) (two frictional faces
carry the weight) and F_max = F_crush. MJX squeezes the cube between two force-controlled
fingers, lifts it on a slow cosine ramp, and reports the rise and the finger normal force; the
outcome is crush (normal force >= F_crush), lift (rose >= lifted_fraction of the lift) or drop.
Pass: closed form and simulation agree on >= `min_agreement` of the forces farther than
`band` (relative) from F_min.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.tasks.tabletop import materials, physics
from mjxlab.tasks.tabletop.experiments.common import geomspace, subplots, write_csv, write_json

OUTCOMES = ("drops", "lifts", "crushes")


@dataclasses.dataclass(frozen=True)
class Config:
    materials: tuple[str, ...] = ("rubber", "wood", "plastic", "steel", "egg", "glass")
    sides: tuple[float, ...] = (0.05, 0.05, 0.05, 0.05, 0.038, 0.05)  # cube edge per material (egg ~57 g)
    force_min: float = 0.5
    force_max: float = 55.0
    n_forces: int = 48
    band: float = 0.05
    min_agreement: float = 0.95
    chunk: int = 64
    grasp: physics.GraspConfig = physics.GraspConfig()


def run(cfg: Config, out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    if len(cfg.sides) != len(cfg.materials):
        raise ValueError(f"sides has {len(cfg.sides)} entries but materials has {len(cfg.materials)}")
    forces = geomspace(cfg.force_min, cfg.force_max, cfg.n_forces)
    mats = [materials.by_name(n) for n in cfg.materials]
    half = np.array(cfg.sides) / 2
    mass = np.array([m.density * s**3 for m, s in zip(mats, cfg.sides)])
    mu = np.array([m.friction for m in mats])
    crush = np.array([m.crush_force for m in mats])
    f_min, f_max = physics.grasp_band(mass, mu, crush)
    predicted = np.asarray(physics.classify(forces[None], f_min[:, None], f_max[:, None]))
    # one batch of simulations: every material x every force, in fixed-size chunks
    H, M, MU, F = (np.broadcast_to(x, (len(mats), len(forces))).reshape(-1) for x in
                   (half[:, None], mass[:, None], mu[:, None], forces[None]))
    fn = jax.jit(jax.vmap(physics.make_grasp_sim(cfg.grasp)))
    cols = [jnp.asarray(x, jnp.float32) for x in (H, M, MU, F)]
    rise, normal = (np.asarray(v).reshape(len(mats), -1) for v in physics.run_in_chunks(fn, cols, cfg.chunk))
    lifted = rise >= cfg.grasp.lifted_fraction * cfg.grasp.lift_height
    simulated = np.where(normal >= crush[:, None], 2, np.where(lifted, 1, 0))
    scored = np.abs(forces[None] - f_min[:, None]) > cfg.band * f_min[:, None]
    agree = (predicted == simulated)
    agreement = float(agree[scored].mean())
    rows = []
    for i, name in enumerate(cfg.materials):
        for j, f in enumerate(forces):
            rows.append({"material": name, "grip_N": f, "f_min_N": f_min[i], "f_max_N": f_max[i], "predicted": OUTCOMES[predicted[i, j]],
                         "simulated": OUTCOMES[simulated[i, j]], "rise_m": rise[i, j], "finger_normal_N": normal[i, j],
                         "scored": bool(scored[i, j]), "agree": bool(agree[i, j])})
    write_csv(out_dir / "grasp_outcomes.csv", rows)
    bands = {name: {"mass_kg": mass[i], "mu": mu[i], "f_min_N": float(f_min[i]), "f_max_N": float(f_max[i]),
                    "safe_band_N": [float(f_min[i]), float(min(f_max[i], cfg.force_max))] if f_min[i] < f_max[i] else None,
                    "agreement": float(agree[i][scored[i]].mean()) if scored[i].any() else None}
             for i, name in enumerate(cfg.materials)}
    metrics = {"agreement_outside_band": agreement, "n_scored": int(scored.sum()), "pass": agreement >= cfg.min_agreement,
               **{f"{k}_f_min_N": v["f_min_N"] for k, v in bands.items()}}
    write_json(out_dir / "grasp.json", {"config": dataclasses.asdict(cfg), "forces": forces, "bands": bands, "metrics": metrics})
    _plot(cfg, forces, predicted, simulated, f_min, f_max, out_dir / "outcome_map.png")
    return metrics


def _plot(cfg, forces, predicted, simulated, f_min, f_max, path):
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["0.6", "tab:green", "tab:red"])
    fig, ax = subplots(1, 2, figsize=(12, 0.6 * len(cfg.materials) + 1.8), sharey=True)
    edges = np.concatenate([[forces[0] / 1.05], np.sqrt(forces[1:] * forces[:-1]), [forces[-1] * 1.05]])
    for a, grid, title in ((ax[0], predicted, "closed form"), (ax[1], simulated, "MJX grasp-and-lift")):
        a.pcolormesh(edges, np.arange(len(cfg.materials) + 1), grid, cmap=cmap, vmin=0, vmax=2)
        for i in range(len(cfg.materials)):
            a.plot([f_min[i]] * 2, [i, i + 1], "k--", lw=1)
            if np.isfinite(f_max[i]):
                a.plot([f_max[i]] * 2, [i, i + 1], "k:", lw=1)
        a.set_xscale("log")
        a.set(xlabel="grip force (N)", title=f"{title} (green lift, red crush, grey drop)")
    ax[0].set_yticks(np.arange(len(cfg.materials)) + 0.5, cfg.materials)
    fig.tight_layout()
    fig.savefig(path, dpi=110)

"""Experiment A, the indistinguishable pair: identical-looking steel and foam cubes pushed in MJX.

The seed "dreamed" displacement with the frictionless f dt^2 / (2m). Here the structured state
(mass, friction) predicts it with Coulomb friction (static threshold, then sliding deceleration),
and both predictions are scored against MJX ground truth across the force sweep. Pass: Coulomb
is within max(abs_tol, rel_tol * truth) of MJX at every force, and the two cubes render to
identical images.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mjxlab.tasks.tabletop import physics, render, scenes, sdf
from mjxlab.tasks.tabletop.experiments.common import geomspace, subplots, write_csv, write_json


@dataclasses.dataclass(frozen=True)
class Config:
    steel_mass: float = 2.0
    steel_mu: float = 0.5
    foam_mass: float = 0.05
    foam_mu: float = 0.3
    force_min: float = 0.2
    force_max: float = 5.0
    n_forces: int = 16
    plot_force: float = 2.0  # trajectory panel
    image_size: int = 64
    abs_tol: float = 0.002  # m
    rel_tol: float = 0.05
    push: physics.PushConfig = physics.PushConfig()


def _cube(mass: float, mu: float, side: float) -> scenes.Objects:
    """One red cube on the table; only mass and friction differ between the pair."""
    one = lambda x: jnp.asarray([x])
    return scenes.Objects(shape=one(sdf.BOX), size=jnp.full((1, 3), side / 2), pos=jnp.array([[0.0, 0.0, side / 2]]),
                          quat=jnp.array([[1.0, 0, 0, 0]]), exists=one(True), material=one(0),
                          colour=jnp.array([[0.8, 0.1, 0.1]]), support=one(scenes.TABLE_SUPPORT), mass=one(mass),
                          friction=one(mu), restitution=one(0.5), crush_force=one(jnp.inf))


def run(cfg: Config, out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    pc = cfg.push
    forces = geomspace(cfg.force_min, cfg.force_max, cfg.n_forces)
    if cfg.plot_force not in forces:
        forces = np.sort(np.append(forces, cfg.plot_force))
    pair = {"steel": (cfg.steel_mass, cfg.steel_mu), "foam": (cfg.foam_mass, cfg.foam_mu)}
    # appearance: render both from the front camera; the images must be equal
    cam = render.named_camera("front", cfg.image_size, cfg.image_size)
    imgs = {k: np.asarray(render.render(_cube(m, mu, pc.side), cam)[0]) for k, (m, mu) in pair.items()}
    image_diff = float(np.abs(imgs["steel"] - imgs["foam"]).max())
    masses = np.array([pair["steel"][0], pair["foam"][0]])[:, None]
    mus = np.array([pair["steel"][1], pair["foam"][1]])[:, None]
    gt, traj = physics.push_batch(pc, masses, mus, forces[None, :])
    gt, traj = np.asarray(gt), np.asarray(traj)
    coul = np.asarray(physics.coulomb_displacement(masses, mus, forces[None], pc.push_time))
    fric0 = np.asarray(physics.frictionless_displacement(masses, forces[None], pc.push_time))
    err = np.abs(coul - gt)
    tol = np.maximum(cfg.abs_tol, cfg.rel_tol * np.abs(gt))
    ok = err <= tol
    rows = []
    for i, f in enumerate(forces):
        row = {"force_N": f}
        for j, k in enumerate(pair):
            row |= {f"{k}_mjx_m": gt[j, i], f"{k}_coulomb_m": coul[j, i], f"{k}_frictionless_m": fric0[j, i],
                    f"{k}_coulomb_abs_err_m": err[j, i], f"{k}_frictionless_abs_err_m": abs(fric0[j, i] - gt[j, i])}
        row["ratio_foam_over_steel_mjx"] = gt[1, i] / max(abs(gt[0, i]), 1e-12)
        rows.append(row)
    write_csv(out_dir / "force_sweep.csv", rows)
    # plots: sweep (log) and trajectories at plot_force
    fig, ax = subplots(1, 2, figsize=(11, 4))
    for j, (k, c) in enumerate(zip(pair, ("tab:gray", "tab:orange"))):
        ax[0].loglog(forces, np.maximum(gt[j], 1e-7), "o", color=c, label=f"{k} MJX")
        ax[0].loglog(forces, np.maximum(coul[j], 1e-7), "-", color=c, label=f"{k} Coulomb (state)")
        ax[0].loglog(forces, fric0[j], ":", color=c, label=f"{k} f dt^2/2m (seed)")
    ax[0].set(xlabel="push force (N)", ylabel="final displacement (m, floor 1e-7)", title="force sweep")
    ax[0].legend(fontsize=7)
    ip = int(np.argmin(np.abs(forces - cfg.plot_force)))
    t = np.linspace(0, pc.horizon, pc.n_traj)
    for j, (k, c) in enumerate(zip(pair, ("tab:gray", "tab:orange"))):
        ax[1].plot(t, traj[j, ip], "o", color=c, ms=3, label=f"{k} MJX")
        ax[1].plot(t, physics.coulomb_trajectory(masses[j, 0], mus[j, 0], forces[ip], pc.push_time, t), "-", color=c, label=f"{k} Coulomb")
    ax[1].set(xlabel="time (s)", ylabel="x (m)", title=f"push at {forces[ip]:.2f} N")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "force_sweep.png", dpi=120)
    imax = len(forces) - 1
    metrics = {
        "images_identical": image_diff == 0.0,
        "image_max_abs_diff": image_diff,
        "coulomb_max_abs_err_steel_m": float(err[0].max()),
        "coulomb_max_abs_err_foam_m": float(err[1].max()),
        "coulomb_max_rel_err_foam": float((err[1] / np.maximum(gt[1], 1e-9)).max()),
        "frictionless_max_rel_err_foam": float((np.abs(fric0[1] - gt[1]) / np.maximum(gt[1], 1e-9)).max()),
        "steel_static_threshold_N": cfg.steel_mass * cfg.steel_mu * physics.G,
        "steel_mjx_max_displacement_m": float(np.abs(gt[0]).max()),
        "foam_mjx_at_max_force_m": float(gt[1, imax]),
        "ratio_foam_over_steel_at_max_force": float(gt[1, imax] / max(abs(gt[0, imax]), 1e-12)),
        "seed_reported_ratio": 7147.0,
        "pass": bool(ok.all() and image_diff == 0.0),
    }
    write_json(out_dir / "push_pair.json", {"config": dataclasses.asdict(cfg), "forces": forces, "mjx": gt,
                                             "coulomb": coul, "frictionless": fric0, "metrics": metrics})
    return metrics

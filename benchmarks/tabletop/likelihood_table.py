"""Experiment B's MJX likelihood table: 36x36 grid x 6 forces and 256x256 x 6, timed after
compilation, and the same simulations with CPU MuJoCo (`mujoco.rollout`, all cores) for the ratio.

    python benchmarks/tabletop/likelihood_table.py [--cpu-sims 2000] [--grids 36 256] [--repeats 3] [--profile 36] [--solvers 100/50 8/8]

`--solvers` caps the MJX constraint solver (iterations/line-search iterations; MuJoCo's 100/50 first):
on a GPU each batched step is the solver's loops, and 8/8 keeps the table within 0.07 of each
cell's likelihood sigma (benchmarks/results/tabletop_solver_caps_cpu.json). The CPU peer keeps
MuJoCo's defaults.

Goal (issue 4): 36x36x6 in <= 1 s of device time, 256x256x6 in <= 10 s, on one H100.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _record import profile, save  # noqa: E402

from mjxlab.tasks.tabletop import physics  # noqa: E402
from mjxlab.tasks.tabletop.experiments import material_grid  # noqa: E402


def grid_args(cfg, n):
    """The flat (mass, mu, force, push_time) inputs of material_grid's n x n x forces table, and its shape."""
    c = material_grid.Config(n_mass=n, n_mu=n)
    m, mu = material_grid.grid(c)
    f = np.asarray(c.forces)
    shape = (n, n, len(f))
    args = [jnp.asarray(np.broadcast_to(x, shape).reshape(-1), jnp.float32) for x in (m[:, None, None], mu[None, :, None], f[None, None])]
    args.append(jnp.full_like(args[0], cfg.push_time))
    return args, shape


def mjx_table(cfg, n, repeats, traced=False):
    args, _ = grid_args(cfg, n)
    t0 = time.perf_counter(); fn = jax.jit(jax.vmap(physics.make_push_sim(cfg))).lower(*args).compile(); compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter(); jax.block_until_ready(fn(*args)); times.append(time.perf_counter() - t0)
    out = {"sims": int(args[0].shape[0]), "steps": int(round(cfg.horizon / cfg.timestep)), "compile_s": compile_s, "run_s": min(times),
           "runs": len(times)}
    if traced:  # where a run's time goes: one more run under the profiler
        out["profile"] = profile(lambda: jax.block_until_ready(fn(*args)))
    return out


def cpu_rollout(cfg, n_sims):
    """CPU MuJoCo on all cores via mujoco.rollout: same model, pushes, horizon."""
    from mujoco import rollout

    model = mujoco.MjModel.from_xml_string(physics._push_xml(cfg))
    nstep = int(round(cfg.horizon / cfg.timestep))
    n_push = int(round(cfg.push_time / cfg.timestep))
    rng = np.random.default_rng(0)
    models = []
    for _ in range(n_sims):
        mm = mujoco.MjModel.from_xml_string(physics._push_xml(cfg))
        mm.body_mass[1] = rng.uniform(0.05, 3.0)
        mm.geom_friction[1, 0] = rng.uniform(0.1, 1.0)
        models.append(mm)
    data = [mujoco.MjData(model) for _ in range(os.cpu_count())]
    state0 = np.zeros((n_sims, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    d0 = mujoco.MjData(model)
    mujoco.mj_getState(model, d0, state0[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0[:] = state0[0]
    # xfrc_applied enters through the control spec as a user-supplied per-step input
    spec = mujoco.mjtState.mjSTATE_XFRC_APPLIED
    ctrl = np.zeros((n_sims, nstep, mujoco.mj_stateSize(model, spec)))
    ctrl[:, :n_push, 6] = rng.uniform(0.5, 16.0, (n_sims, 1))  # body 1, force x
    t0 = time.perf_counter()
    rollout.rollout(models, data, state0, ctrl, control_spec=spec, nstep=nstep)
    return {"sims": n_sims, "steps": nstep, "run_s": time.perf_counter() - t0, "threads": os.cpu_count()}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--grids", type=int, nargs="+", default=[36, 256])
    ap.add_argument("--cpu-sims", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per grid after its compile (the best is kept)")
    ap.add_argument("--profile", type=int, nargs="*", default=[], help="grid sizes whose run is also traced (jax.profiler)")
    ap.add_argument("--solvers", nargs="+", default=["100/50"], help="iterations/ls_iterations caps of the MJX solver")
    a = ap.parse_args(argv)
    cfg = material_grid.Config().push
    out = {"push_config": cfg.__dict__}
    # the CPU peer first (a few seconds): a grid cut by its time limit still has its ratio
    cpu = cpu_rollout(cfg, a.cpu_sims)
    out["cpu_rollout"] = cpu
    per_sim_cpu = cpu["run_s"] / cpu["sims"]
    save("tabletop_likelihood_table", out)
    for solver in a.solvers:
        iterations, ls_iterations = (int(v) for v in solver.split("/"))
        capped = dataclasses.replace(cfg, solver_iterations=iterations, solver_ls_iterations=ls_iterations)
        suffix = "" if solver == "100/50" else f"_solver_{iterations}_{ls_iterations}"
        for n in a.grids:  # each figure saved as soon as it is measured: a cut run keeps what it had
            r = {"solver": solver, **mjx_table(capped, n, a.repeats, n in a.profile)}
            r["cpu_rollout_estimate_s"] = per_sim_cpu * r["sims"]
            r["speedup_vs_cpu"] = r["cpu_rollout_estimate_s"] / r["run_s"]
            out[f"mjx_{n}x{n}x6{suffix}"] = r
            save("tabletop_likelihood_table", out)


if __name__ == "__main__":
    main()

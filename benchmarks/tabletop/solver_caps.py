"""Do the tabletop MJX worlds still give the same answers when the constraint solver is capped?

    python benchmarks/tabletop/solver_caps.py --caps 100/50 8/8 4/4 2/2 1/4 [--grid 8] [--scenes 16]

For each `iterations/ls_iterations` cap (PushConfig / SceneConfig .solver_iterations,
.solver_ls_iterations; MuJoCo's defaults are 100/50):

* experiment B's likelihood table D[mass, mu, force] on a grid x grid x 6 table (material_grid's
  Config: its push settings, grid spacing and force list), compiled and timed, and its deviation
  from the 100/50 table: max and median |D_cap - D_default| (mm), and the max deviation over the
  smallest sigma the likelihood uses (material_grid.sigma_lik: observation noise and the cell's
  discretisation spread in quadrature, on the default table) and over each cell's own sigma;
* the scene labeller's settle (sample_objects + make_settle: MJX steps, contacts, support) on a
  batch of scenes with the same keys: max deviation of the settled positions of existing objects
  (mm) and whether the "on" relation and the active contact pairs are identical to 100/50's.

Why: on a GPU each MJX step of these worlds is bound by the solver's while loops (a profile of
the 36 grid: 466 kernel launches per step); a cap is only worth its speed if the answers stay.
Writes benchmarks/results/tabletop_solver_caps_<backend>.json (after every cap: a cut run keeps
what it measured).

CPU caveat (jax 0.10.2, 2 cores): the 8-object settle of 16 scenes never finishes its first run
(compiled, then every thread parked: XLA's batched LAPACK Cholesky of MJX's Newton solver waits
in ParallelBatchMap on a saturated pool); `--max-objects 4` runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _record import save  # noqa: E402
from likelihood_table import grid_args  # noqa: E402

from mjxlab.run import provenance as prov  # noqa: E402
from mjxlab.tasks.tabletop import physics, scenes  # noqa: E402
from mjxlab.tasks.tabletop.experiments import material_grid  # noqa: E402

DEFAULT = (100, 50)  # MuJoCo's opt.iterations / opt.ls_iterations


def _timed(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return out, compile_s, min(times)


def push_table(cap, n, repeats):
    """D [n, n, n_forces] with material_grid's push settings under this cap, as likelihood_table builds it."""
    cfg = dataclasses.replace(material_grid.Config().push, solver_iterations=cap[0], solver_ls_iterations=cap[1])
    args, shape = grid_args(cfg, n)
    (disp, _), compile_s, run_s = _timed(jax.vmap(physics.make_push_sim(cfg)), args, repeats)
    return np.asarray(disp).reshape(shape), compile_s, run_s


def settle_batch(cap, n_scenes, max_objects, settle_steps, repeats):
    """Settled Objects + Labels of the same keys' scenes under this cap (no rendering: labels only)."""
    cfg = scenes.SceneConfig(max_objects=max_objects, settle_steps=settle_steps,
                             solver_iterations=cap[0], solver_ls_iterations=cap[1])
    settle = scenes.make_settle(cfg)

    def one(key):
        obj = scenes.sample_objects(jax.random.split(key)[0], cfg)  # the labeller's object key
        return obj, settle(obj)

    keys = jax.random.split(jax.random.PRNGKey(0), n_scenes)
    out, compile_s, run_s = _timed(jax.vmap(one), (keys,), repeats)
    return jax.device_get(out), compile_s, run_s


def push_deviation(D, D0, mc):
    m, mu = material_grid.grid(mc)
    disc = material_grid.discretisation_sigma(D0)
    s = np.asarray(material_grid.sigma_lik(mc, jnp.asarray(D0), disc))
    dev = np.abs(D - D0)
    i, j, k = np.unravel_index(np.argmax(dev), dev.shape)
    moved, moved0 = D > mc.sigma_abs, D0 > mc.sigma_abs
    return {"max_abs_dev_mm": float(dev.max() * 1e3), "median_abs_dev_mm": float(np.median(dev) * 1e3),
            "max_rel_dev_of_moving": float((dev / np.maximum(D0, mc.sigma_abs))[moved0].max()) if moved0.any() else 0.0,
            "sigma_min_mm": float(s.min() * 1e3), "max_dev_over_sigma_min": float(dev.max() / s.min()),
            "max_dev_over_cell_sigma": float((dev / s).max()),
            "moved_cells_changed": int((moved != moved0).sum()),
            "worst_cell": {"mass_kg": float(m[i]), "mu": float(mu[j]), "force_N": float(mc.forces[k]),
                           "D_default_m": float(D0[i, j, k]), "D_cap_m": float(D[i, j, k]), "cell_sigma_mm": float(s[i, j, k] * 1e3)}}


def scene_deviation(out, out0):
    (obj, lab), (_, lab0) = out, out0
    ex = np.asarray(obj.exists)
    dpos = np.linalg.norm(np.asarray(lab.objects.pos) - np.asarray(lab0.objects.pos), axis=-1)[ex]
    on_same = np.all(np.asarray(lab.on) == np.asarray(lab0.on), axis=(1, 2))
    act, act0 = np.asarray(lab.contact_active), np.asarray(lab0.contact_active)
    pair_same = np.all(np.asarray(lab.contact_pair) == np.asarray(lab0.contact_pair), axis=(1, 2)) & np.all(act == act0, axis=1)
    intended = np.array([np.array_equal(np.asarray(lab.on[b]), np.asarray(scenes.intended_on(jax.tree.map(lambda x: x[b], obj))))
                         for b in range(ex.shape[0])])
    fn, fn0 = np.asarray(lab.normal_force_on), np.asarray(lab0.normal_force_on)
    # the contact rows that differ (pair or active flag): how strong were they in either run?
    rows = (np.any(np.asarray(lab.contact_pair) != np.asarray(lab0.contact_pair), -1) | (act != act0))
    fn_rows = np.maximum(np.abs(np.asarray(lab.contact_force)[..., 0]), np.abs(np.asarray(lab0.contact_force)[..., 0]))[rows]
    return {"max_pos_dev_mm": float(dpos.max() * 1e3), "median_pos_dev_mm": float(np.median(dpos) * 1e3),
            "on_identical_scenes": int(on_same.sum()), "contacts_identical_scenes": int(pair_same.sum()),
            "labels_identical": bool(on_same.all() and pair_same.all()), "on_matches_intended_scenes": int(intended.sum()),
            "max_support_force_dev_N": float(np.abs(fn - fn0).max()),
            "contact_rows_differing": int(rows.sum()), "max_normal_force_of_differing_rows_N": float(fn_rows.max()) if rows.any() else 0.0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--caps", nargs="+", default=["100/50", "8/8", "4/4", "2/2", "1/4"], help="iterations/ls_iterations pairs")
    ap.add_argument("--grid", type=int, default=8, help="grid x grid masses x frictions, x material_grid's 6 forces")
    ap.add_argument("--scenes", type=int, default=16, help="scenes settled per cap (0: skip the scene labeller)")
    ap.add_argument("--max-objects", type=int, default=8, help="SceneConfig default 8 (on a 2-core CPU use 4: see the caveat above)")
    ap.add_argument("--settle", type=int, default=60, help="settle steps (SceneConfig default 60)")
    ap.add_argument("--repeats", type=int, default=1, help="timed runs after each compile (the best is kept)")
    a = ap.parse_args(argv)
    caps = [tuple(int(v) for v in c.split("/")) for c in a.caps]
    if DEFAULT in caps:
        caps.remove(DEFAULT)
    caps.insert(0, DEFAULT)  # the reference, measured first
    mc = material_grid.Config(n_mass=a.grid, n_mu=a.grid)
    name = f"tabletop_solver_caps_{jax.default_backend()}"
    out = {"cpu": prov.cpu_device(), "loadavg_start": prov.loadavg(), "jax": jax.__version__,
           "push_config": dataclasses.asdict(mc.push), "push_steps": int(round(mc.push.horizon / mc.push.timestep)),
           "grid": [a.grid, a.grid, len(mc.forces)], "forces": list(mc.forces),
           "sigma": {"sigma_abs_m": mc.sigma_abs, "sigma_rel": mc.sigma_rel,
                     "likelihood": "material_grid.sigma_lik: sqrt((sigma_abs + sigma_rel d)^2 + discretisation_sigma(D_100/50)^2)"},
           "scenes": {"batch": a.scenes, "max_objects": a.max_objects, "settle_steps": a.settle}, "repeats": a.repeats, "results": []}
    ref = {}
    lines = []
    for cap in caps:
        row = {"iterations": cap[0], "ls_iterations": cap[1]}
        D, c_s, r_s = push_table(cap, a.grid, a.repeats)
        ref.setdefault("D", D)
        row["push"] = {"sims": int(D.size), "compile_s": round(c_s, 2), "run_s": round(r_s, 3), **push_deviation(D, ref["D"], mc)}
        row["push"]["speedup_vs_default"] = round(out["results"][0]["push"]["run_s"] / r_s, 2) if out["results"] else 1.0
        p = row["push"]
        w = p["worst_cell"]
        line = (f"cap {cap[0]}/{cap[1]}: push {p['sims']} sims compile {p['compile_s']:.1f} s run {p['run_s']:.2f} s "
                f"(x{p['speedup_vs_default']:.2f}) |dD| max {p['max_abs_dev_mm']:.4f} mm median {p['median_abs_dev_mm']:.4f} mm "
                f"= {p['max_dev_over_sigma_min']:.2e} of sigma_min {p['sigma_min_mm']:.2f} mm (per cell {p['max_dev_over_cell_sigma']:.2e}), "
                f"moved cells changed {p['moved_cells_changed']}, worst cell m={w['mass_kg']:.3g} kg mu={w['mu']:.2f} "
                f"F={w['force_N']:g} N D={w['D_default_m']:.4f}->{w['D_cap_m']:.4f} m")
        if a.scenes > 0:
            s_out, c_s, r_s = settle_batch(cap, a.scenes, a.max_objects, a.settle, a.repeats)
            ref.setdefault("scenes", s_out)
            row["scenes"] = {"compile_s": round(c_s, 2), "run_s": round(r_s, 3), **scene_deviation(s_out, ref["scenes"])}
            row["scenes"]["speedup_vs_default"] = round(out["results"][0]["scenes"]["run_s"] / r_s, 2) if out["results"] else 1.0
            s = row["scenes"]
            line += (f"; scenes {a.scenes} compile {s['compile_s']:.1f} s run {s['run_s']:.2f} s (x{s['speedup_vs_default']:.2f}) "
                     f"pos dev max {s['max_pos_dev_mm']:.4f} mm, on identical {s['on_identical_scenes']}/{a.scenes}, "
                     f"contacts identical {s['contacts_identical_scenes']}/{a.scenes} ({s['contact_rows_differing']} rows differ, "
                     f"normal force <= {s['max_normal_force_of_differing_rows_N']:.2g} N), on = intended {s['on_matches_intended_scenes']}/{a.scenes}")
        out["results"].append(row)
        lines.append(line)
        out["summary"] = lines
        save(name, out)
        print(line, flush=True)
    print("\n".join(lines))


if __name__ == "__main__":
    main()

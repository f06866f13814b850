"""Each experiment on its CI preset asserts its own pass criterion (configs/tabletop/*_quick.yaml)."""

import json
from pathlib import Path

import numpy as np
import pytest

from mjxlab import config
from mjxlab.errors import ConfigError
from mjxlab.tasks.tabletop import physics
from mjxlab.tasks.tabletop.experiments import grasp, material_grid, push_benchmark, push_pair

ROOT = Path(__file__).resolve().parents[2]


def _cfg(module, name, *overrides):
    return config.build(module.Config, config.read_yaml(ROOT / f"configs/tabletop/{name}_quick.yaml"), list(overrides))


def test_push_pair_coulomb_matches_mjx(tmp_path):
    m = push_pair.run(_cfg(push_pair, "push_pair"), tmp_path)
    assert m["images_identical"], "steel and foam must look the same"
    assert m["pass"], m  # Coulomb within max(2 mm, 5%) of MJX at every force
    assert m["ratio_foam_over_steel_at_max_force"] > 100
    assert m["frictionless_max_rel_err_foam"] > m["coulomb_max_rel_err_foam"]
    for f in ("force_sweep.csv", "force_sweep.png", "push_pair.json"):
        assert (tmp_path / f).is_file()


def test_a_large_batch_of_pushes_runs_in_chunks_on_the_cpu_only():
    # one CPU execution of ~4,000 pushes never finishes (XLA:CPU threads idle): push_batch splits it there
    cap = physics.CPU_MAX_PUSHES_PER_EXECUTION
    assert physics.execution_chunk(0, 4000, "cpu") == cap
    assert physics.execution_chunk(0, cap, "cpu") == 0  # small batches stay one execution
    assert physics.execution_chunk(0, 4000, "gpu") == 0
    assert physics.execution_chunk(64, 4000, "cpu") == 64  # a chunk the config asks for wins


def test_capped_push_solver_reaches_the_model_and_still_slides_as_coulomb():
    """PushConfig.solver_iterations / solver_ls_iterations land in the MJX model's opt, and a push
    with the solver capped at 8/8 (benchmarks/tabletop/solver_caps.py) still slides as Coulomb
    says within experiment A's own tolerance max(2 mm, 5%); a push below mu m g stays put. One
    compile: 3 pushes, 100 steps. A cap below 1 is refused, naming the field."""
    cfg = physics.PushConfig(timestep=0.004, push_time=0.1, horizon=0.4, solver_iterations=8, solver_ls_iterations=8)
    mx = physics.push_model(cfg)
    assert (mx.opt.iterations, mx.opt.ls_iterations) == (8, 8)
    assert (physics.push_model(physics.PushConfig()).opt.iterations, physics.PushConfig().solver_ls_iterations) == (100, 50)
    mass, mu, force = np.array([0.5, 1.0, 1.0]), np.array([0.3, 0.5, 0.5]), np.array([4.0, 8.0, 2.0])  # 68 mm, 25 mm, stuck
    disp, _ = physics.push_batch(cfg, mass, mu, force)
    truth = np.asarray(physics.coulomb_displacement(mass, mu, force, cfg.push_time))
    assert truth[0] > 0.05 and truth[2] == 0.0
    err = np.abs(np.asarray(disp) - truth)  # 8/8 gives 100/50's 68.76/25.37/0.14 mm; 2/2 fails (78.2/13.6/-5.4 mm)
    assert np.all(err <= np.maximum(0.002, 0.05 * truth)), (np.asarray(disp), truth)
    with pytest.raises(ConfigError, match="solver_ls_iterations"):
        physics.PushConfig(solver_ls_iterations=0)
    with pytest.raises(ConfigError, match="PushConfig.solver_iterations = 0"):
        config.build(material_grid.Config, {}, ["push.solver_iterations=0"])


def test_material_grid_mass_error_bound(tmp_path):
    cfg = _cfg(material_grid, "material_grid")
    m = material_grid.run(cfg, tmp_path)
    assert len(cfg.materials) >= 4 and cfg.n_trials >= 10 and cfg.max_pushes <= 6
    assert m["pass_policy"] == "eig"
    assert m["pass"], m  # the rule: median and worst trial < 20% after <= 6 pushes, every material
    for name in cfg.materials:
        assert m[f"eig_{name}_worst_err_final"] < 0.2 and m[f"eig_{name}_median_err_final"] < 0.2
    # the seed's random-force protocol is scored by the same rule and reported, pass or fail
    assert m["random_pass"] == all(m[f"random_{n}_worst_err_final"] < 0.2 and m[f"random_{n}_median_err_final"] < 0.2
                                   for n in cfg.materials)
    assert m["random_pass"] or m["random_failure"]
    assert np.isfinite(m["random_mean_pushes_to_bound"])
    saved = json.loads((tmp_path / "material_grid.json").read_text())["metrics"]
    assert saved["random_pass"] == m["random_pass"] and saved["random_failure"] == m["random_failure"]
    assert (tmp_path / "convergence.png").is_file()


def test_grasp_band_agreement(tmp_path):
    m = grasp.run(_cfg(grasp, "grasp"), tmp_path)
    assert m["n_scored"] >= 30
    assert m["agreement_outside_band"] >= 0.95, m
    assert (tmp_path / "outcome_map.png").is_file()


@pytest.fixture(scope="module")
def benchmark_runs(tmp_path_factory):
    out = {}
    for shuffle in (False, True):
        d = tmp_path_factory.mktemp(f"bench_{shuffle}")
        out[shuffle] = (push_benchmark.run(_cfg(push_benchmark, "push_benchmark", f"shuffle_states={shuffle}"), d), d)
    return out


def test_push_benchmark_verdict_is_computed_and_certifies(benchmark_runs):
    m, d = benchmark_runs[False]
    assert m["certified"] == (m["bootstrap_lower_bound"] > 0 and m["rho"] >= 0.2 and m["positive_gap_every_seed"])
    assert m["certified"], m
    for f in ("metrics.json", "seed_metrics.csv", "ood_predictions.csv", "utilisation_trace.csv", "benchmark.png"):
        assert (d / f).is_file()
    assert json.loads((d / "metrics.json").read_text())["verdict"] == "certified"


def test_push_benchmark_state_information_vanishes_with_shuffled_states(benchmark_runs):
    # the control: states of other episodes carry nothing, so the state branch no longer beats
    # the training mean under the certification rule (it does with the true states). Against the
    # image probe the shuffled verdict depends on how badly that probe extrapolates to the unseen
    # cameras (at CI sizes worse than the mean: docs/tabletop/fairness_and_certification.md)
    m, _ = benchmark_runs[True]
    true_states = benchmark_runs[False][0]
    assert true_states["constant_vs_state"]["certified"], true_states
    assert not m["constant_vs_state"]["certified"], m
    assert m["ood_state_mae"] > true_states["ood_state_mae"]
    assert m["ood_image_mae"] == true_states["ood_image_mae"]  # the switch touches the state branch alone

"""Suite-wide speed-ups: most of the suite's time is XLA compilation on CPU.

* One persistent JAX compilation cache for the whole session, shared by the xdist workers and by
  every subprocess they start (`mjxlab train` and its resume, submitit jobs, notebook kernels
  inherit the environment), so a program compiled in one process is loaded in the others.
* Under `pytest -n` (`--dist loadgroup`, see pyproject.toml), the tests that share a module- or
  session-scoped fixture of this suite run on one worker, so that the fixture is built once, and
  the most expensive tests go first, so that the two workers finish together.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

import mjxlab  # noqa: F401  (its XLA:CPU defaults, set before any test creates a JAX backend)

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the first process of the session (the controller under xdist)
    _CACHE_DIR = tempfile.mkdtemp(prefix="mjxlab-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE_DIR
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
else:
    _CACHE_DIR = None

# Rough seconds of the expensive tests on 2 cores (`--durations`, this file in effect), fixture set-up
# included; a group of tests that share a fixture goes by its most expensive entry. They are
# scheduled longest first; everything else keeps its collection order after them.
COST = {
    "tests/test_notebooks.py::test_field_graph_notebook_runs": 125,
    "tests/test_jobs.py::test_every_job_trains_resumes_evaluates_and_exports[act_arm]": 120,  # quiet-machine guesses
    "tests/test_jobs.py::test_every_job_trains_resumes_evaluates_and_exports[lane_keeping]": 90,
    "tests/test_jobs.py::test_every_job_trains_resumes_evaluates_and_exports[field_graph]": 90,
    "tests/test_notebooks.py::test_notebook_runs_and_shows_its_figures": 110,
    "tests/arm/test_act.py::test_act_trains_and_its_loss_falls": 90,  # with the tests/arm demos
    "tests/field_graph/test_models.py::test_swapped_materials_are_a_hard_negative": 85,  # the module's fixtures
    "tests/tabletop/test_scenes.py::test_contacts_reproduce_the_support_relation": 70,
    "tests/export/test_export_act.py::test_parity_report_on_recorded_frames": 70,
    "tests/test_cli_train.py::test_training_writes_a_complete_run_directory": 65,
    "tests/lane_keeping/test_env.py::test_mjx_robot_tracks_the_kinematic_model": 60,
    "tests/field_graph/test_models.py::test_quick_pipeline_trains_every_phase_and_resumes": 60,
    "tests/field_graph/test_field_query.py::test_grasp_band_is_m_g_over_two_mu": 55,
    "tests/test_cli_train.py::test_kill_then_resume": 55,
    "tests/test_sweep.py::test_submitit_local_job_array": 40,
    "tests/export/test_export_lane.py::test_parity_report_recorded_observations_and_closed_loop": 35,
    "tests/test_parallel.py::test_env_batch_split_over_four_devices_matches_one_device": 35,
    "tests/tabletop/test_experiments.py::test_push_benchmark": 35,
    "tests/tabletop/test_experiments.py": 25,
    "tests/test_ppo.py::test_unrolled_update_equals_looped_update": 20,
    "tests/test_cli_train.py::test_nan_stops": 15,
    "tests/test_ppo.py::test_ppo_learns_the_toy_task": 15,
    "tests/field_graph/test_field_query.py::test_quick_config_training_lowers_the_loss": 15,
    "tests/tabletop/test_geometry.py::test_depth_matches_mjx_ray": 12,
    "tests/test_ppo.py": 8,
    "tests/tabletop/test_geometry.py": 7,
    "tests/test_cli_train.py::test_typo_in_config_fails_fast": 7,
}


def pytest_unconfigure(config):
    if _CACHE_DIR is not None:
        shutil.rmtree(_CACHE_DIR, ignore_errors=True)


def _shared_fixture_owners(item: pytest.Item) -> set[str]:
    """Where the module- and session-scoped fixtures of this suite that `item` uses live: its
    module, or the folder of the conftest.py that defines a session fixture."""
    owners = set()
    for name in item.fixturenames:
        for fixturedef in item._fixtureinfo.name2fixturedefs.get(name, ()):
            if not fixturedef.baseid.startswith("tests"):  # pytest's own and plugins' fixtures
                continue
            if fixturedef.scope == "session":
                owners.add(fixturedef.baseid)
            elif fixturedef.scope == "module":
                owners.add(item.nodeid.split("::")[0])
    return owners


def _cost(item: pytest.Item) -> float:
    return max((s for prefix, s in COST.items() if item.nodeid.startswith(prefix)), default=0.0)


def pytest_collection_modifyitems(config, items):
    # tests that share an owner share a group, transitively (union-find over the owners)
    parent: dict[str, str] = {}

    def root(owner: str) -> str:
        while parent.setdefault(owner, owner) != owner:
            owner = parent[owner]
        return owner

    owners = {item: sorted(_shared_fixture_owners(item)) for item in items}
    for first, *rest in filter(None, owners.values()):
        for other in rest:
            parent[root(other)] = root(first)
    unit = {item: root(o[0]) if o else item.nodeid for item, o in owners.items()}
    for item, o in owners.items():
        if o:
            item.add_marker(pytest.mark.xdist_group(unit[item]))
    unit_cost: dict[str, float] = {}
    for item in items:
        unit_cost[unit[item]] = max(unit_cost.get(unit[item], 0.0), _cost(item))
    items.sort(key=lambda item: -unit_cost[unit[item]])  # stable: the rest keeps its order

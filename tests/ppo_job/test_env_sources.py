"""Bring-your-own-env PPO (`task: ppo`): env sources, the CLI on an import-path env, Playground."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mjxlab import cli
from mjxlab.config import ConfigError, build
from mjxlab.envs import sources
from mjxlab.tasks.ppo import job

HERE = Path(__file__).parent
TINY = ["env.episode_length=10", "ppo.num_envs=16", "ppo.unroll_length=5", "ppo.num_minibatches=2", "ppo.num_epochs=2",
        "ppo.updates_per_chunk=5", "network.hidden=[16]", "network.value_hidden=[16]", "eval.episodes=4",
        "eval.periodic_episodes=4", "loop.eval_every_chunks=2", "loop.checkpoint_every_chunks=2", "loop.progress_bar=false"]


@pytest.fixture(autouse=True)
def own_env_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE))


@pytest.mark.parametrize("values,match", [
    ({}, "name exactly one env source"),
    ({"playground": "CartpoleBalance", "make": "own_env:make"}, "env.playground='CartpoleBalance', env.make='own_env:make'"),
    ({"make": "own_env"}, "expected 'package.module:function'"),
    ({"make": "no_such_module_xyz:make"}, "cannot import 'no_such_module_xyz'"),
    ({"make": "own_env:nothing"}, "has no callable 'nothing'"),
    ({"playground": "CartpoleBalanse"}, "is not a Playground env"),
    ({"brax": "no_such_brax_env"}, "is not a brax env"),
])
def test_a_wrong_env_source_is_refused_by_name(values, match):
    with pytest.raises(ConfigError, match=match):
        sources.make_base_env(sources.EnvSourceConfig(**values))


@pytest.fixture(scope="module")
def own_env_run(tmp_path_factory):
    """`mjxlab train` on a config whose env is an import path (a user's module)."""
    sys.path.insert(0, str(HERE))
    root = tmp_path_factory.mktemp("runs")
    cfg_file = root / "own.yaml"
    cfg_file.write_text("task: ppo\nenv:\n  make: own_env:make\n")
    assert cli.main(["train", str(cfg_file), *TINY, "ppo.total_env_steps=4000", "--runs", str(root)]) == 0
    (run,) = [p for p in root.iterdir() if p.is_dir()]
    return root, cfg_file, run


def test_an_import_path_env_learns_and_writes_the_run_directory(own_env_run):
    _, _, run = own_env_run
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    curve = [r["eval/episode_reward"] for r in rows if r.get("eval/episode_reward") is not None]
    assert curve[-1] > curve[0] + 1.0  # 10 steps of -mean|a - 0.9 sign(o)|: untrained about -9
    summary = json.loads((run / "summary.json").read_text())
    assert summary["final_eval"]["env"] == "make:own_env:make"
    assert any((run / "checkpoints").iterdir()) and any((run / "plots").glob("*.png"))


def test_eval_takes_the_jobs_options_and_refuses_others_by_name(own_env_run, capsys):
    _, _, run = own_env_run
    assert cli.main(["eval", str(run), "--episodes", "3"]) == 0
    written = json.loads((run / "eval" / "eval-last.json").read_text())
    assert np.shape(written["episode_return"]) == (1, 3)
    capsys.readouterr()
    assert cli.main(["eval", str(run), "--track", "x.json"]) == 2
    assert "ppo eval takes no --track" in capsys.readouterr().err


def test_sweep_trains_three_seeds_of_an_import_path_env(own_env_run):
    root, cfg_file, _ = own_env_run
    assert cli.main(["sweep", str(cfg_file), *TINY, "ppo.total_env_steps=800", "--seeds", "0-2", "--runs", str(root / "sweep")]) == 0
    (run,) = list((root / "sweep").iterdir())
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert len(last["eval/episode_reward_per_seed"]) == 3


def test_a_brax_registered_env_trains_through_brax_s_registry(tmp_path):
    import brax.envs

    import own_env

    brax.envs.register_environment("mjxlab_test_sign_match", own_env.SignMatch)
    cfg = build(job.Config, {"task": "ppo"}, ["env.brax=mjxlab_test_sign_match", *TINY, "ppo.total_env_steps=400"])
    from mjxlab.run.rundir import RunDir

    summary = job.train(cfg, RunDir.create(tmp_path, "brax_env", cfg))
    assert summary["final_eval"]["env"] == "brax:mjxlab_test_sign_match"
    assert np.isfinite(summary["final_eval"]["eval/episode_reward"])


def test_a_playground_env_trains_with_its_published_wrappers(tmp_path):
    """CartpoleBalance through mujoco_playground.registry.load (impl jax on CPU): episodes are cut
    at env.episode_length with brax's truncation flag, and evaluation counts whole episodes."""
    cfg = build(job.Config, {"task": "ppo"}, ["env.playground=CartpoleBalance", *TINY, "env.episode_length=20",
                                              "ppo.total_env_steps=400"])
    from mjxlab.run.rundir import RunDir

    summary = job.train(cfg, RunDir.create(tmp_path, "playground", cfg))
    final = summary["final_eval"]
    assert final["env"] == "playground:CartpoleBalance" and final["episode_length_mean"] == 20.0
    assert 0.0 < final["eval/episode_reward"] <= 20.0  # dm_control rewards are in [0, 1] per step


def test_a_time_limit_reaches_ppo_as_truncation_through_the_auto_reset():
    """An import-path env cut by env.episode_length: the step that ends the episode carries
    done = truncation = 1 (PPO bootstraps through it) and the next step starts a new episode."""
    import jax
    import jax.numpy as jnp

    cfg = build(sources.EnvSourceConfig, {"make": "own_env:make", "episode_length": 3})
    env = sources.wrap_for_training(sources.make_base_env(cfg), cfg)
    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 2))
    flags = []
    for _ in range(4):
        state = env.step(state, jnp.zeros((2, 3)))
        flags.append((np.asarray(state.done).tolist(), np.asarray(state.info["truncation"]).tolist()))
    assert flags == [([0, 0], [0, 0]), ([0, 0], [0, 0]), ([1, 1], [1, 1]), ([0, 0], [0, 0])]

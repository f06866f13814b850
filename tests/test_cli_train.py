"""The training CLI end to end on a tiny config: run directory, resume after a kill, NaN guard,
bad configs rejected before anything compiles, and a vmapped two-seed sweep."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mjxlab import config as config_lib
from mjxlab.run.rundir import read_jsonl

TINY = Path(__file__).parent / "configs" / "tiny.yaml"


def mjxlab(*args, cwd, timeout=600, check=True):
    proc = subprocess.run([sys.executable, "-m", "mjxlab.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"mjxlab {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def only_run(root: Path) -> Path:
    runs = sorted((root / "runs").iterdir())
    assert len(runs) == 1
    return runs[0]


def test_typo_in_config_fails_fast_and_lists_valid_keys(tmp_path):
    t = time.time()
    proc = mjxlab("train", str(TINY), "ppo.num_env=4", cwd=tmp_path, check=False)
    assert proc.returncode == 2
    assert "unknown config key 'ppo.num_env'" in proc.stderr and "did you mean 'ppo.num_envs'" in proc.stderr
    assert "valid keys here:" in proc.stderr and "unroll_length" in proc.stderr
    proc = mjxlab("train", str(TINY), "ppo.num_envs=many", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "ppo.num_envs" in proc.stderr
    assert time.time() - t < 60  # rejected before anything compiles
    assert not (tmp_path / "runs").exists()


def test_config_overrides_merge_into_frozen_dataclasses():
    cfg = config_lib.load_config(TINY, ["ppo.num_envs=4", "env.camera.width=20"])
    assert cfg.ppo.num_envs == 4 and cfg.env.camera.width == 20 and cfg.ppo.gamma == 0.995
    with pytest.raises(Exception):
        cfg.ppo.num_envs = 5  # frozen
    with pytest.raises(config_lib.ConfigError, match="valid keys here"):
        config_lib.load_config(TINY, ["nope=1"])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    mjxlab("train", str(TINY), "loop.num_seeds=2", cwd=root)
    return only_run(root)


def test_training_writes_a_complete_run_directory(trained):
    run = trained
    cfg = config_lib.build(type(config_lib.load_config(TINY)), __import__("yaml").safe_load((run / "config.yaml").read_text()))
    assert cfg.loop.num_seeds == 2  # the resolved config, overrides included
    rows = read_jsonl(run / "metrics.jsonl")
    assert [r["update"] for r in rows] == [0, 2, 4, 6]  # update 0: the untrained policy's evaluation
    assert rows[-1]["env_steps"] == 6 * 64 * 2  # updates x batch x seeds
    assert "eval/progress_median" in rows[-1] and "ppo/value_loss" in rows[1]
    assert any(p.name.startswith("events") for p in (run / "tb").iterdir())
    assert (run / "plots" / "learning_curves.png").stat().st_size > 10_000
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == [4, 6]
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["final_eval"]["per_seed_progress_median"]) == 2
    assert (run / "eval" / "eval_seed0_failure_histogram.png").exists() and (run / "eval" / "eval_rollout.gif").exists()


def test_sweep_summary_reads_the_seeds_of_a_vmapped_run(trained, tmp_path):
    proc = mjxlab("sweep", "--summarise", str(trained), "--out", str(tmp_path), cwd=tmp_path)
    assert "| all runs | 1 | 2 |" in proc.stdout
    table = json.loads((tmp_path / "summary.json").read_text())
    assert [s["seed"] for s in table["seeds"]] == [0, 1]  # per-seed values from one run directory
    rows = read_jsonl(trained / "metrics.jsonl")
    assert [s["last eval/progress_median"] for s in table["seeds"]] == pytest.approx(rows[-1]["eval/progress_median_per_seed"])
    assert table["seeds"][0]["env steps"] == 6 * 64  # per seed, not summed over the two
    assert (tmp_path / "summary.png").exists()


def test_eval_cli_reads_the_checkpoint(trained):
    proc = mjxlab("eval", str(trained), "--no-video", cwd=trained.parent.parent)
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    assert summary["episodes"] == 2 * 12 and 0.0 < summary["progress_median"] <= 1.0


def test_kill_then_resume_continues_from_the_last_checkpoint(tmp_path):
    cmd = [sys.executable, "-m", "mjxlab.cli", "train", str(TINY), "ppo.total_env_steps=1280", "loop.checkpoint_every_chunks=1", "loop.eval_every_chunks=0"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 400
    run = None
    while time.time() < deadline:
        runs = list((tmp_path / "runs").glob("*")) if (tmp_path / "runs").exists() else []
        if runs and any(p.name.isdigit() and int(p.name) >= 4 for p in (runs[0] / "checkpoints").iterdir()):
            run = runs[0]
            break
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert run is not None, "no checkpoint appeared"
    last_ckpt = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    before = [r["update"] for r in read_jsonl(run / "metrics.jsonl") if r["update"] <= last_ckpt]
    assert last_ckpt < 20 and before == list(range(2, last_ckpt + 1, 2))
    out = mjxlab("train", "--resume", str(run), cwd=tmp_path)
    assert "resumed from" in out.stdout and f"at update {last_ckpt}" in out.stdout
    updates = [r["update"] for r in read_jsonl(run / "metrics.jsonl")]
    # same step counter, metrics continue without gaps or duplicates, to the end of the budget
    assert updates == list(range(2, 21, 2))  # (eval_every_chunks=0: no baseline row)


def test_nan_stops_the_run_with_a_clear_error_and_keeps_the_last_good_checkpoint(tmp_path):
    proc = mjxlab("train", str(TINY), "ppo.inject_nan_at_update=4", "loop.checkpoint_every_chunks=1", cwd=tmp_path, check=False)
    assert proc.returncode == 3
    assert "non-finite values after update" in proc.stderr and "last good checkpoint" in proc.stderr
    run = only_run(tmp_path)
    kept = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [2, 4]  # update 5 (the poisoned one, in the chunk ending at 6) was never saved

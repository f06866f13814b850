"""The training CLI end to end on a tiny config: run directory, resume after a kill, NaN guard,
bad configs rejected before anything compiles, and a vmapped two-seed sweep."""

import json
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
def training(tmp_path_factory):
    """(run directory, what `mjxlab train` printed through a pipe) of a tiny two-seed run, with the
    progress line of a non-terminal every chunk and the rollout GIF of the whole episode."""
    root = tmp_path_factory.mktemp("train")
    proc = mjxlab("train", str(TINY), "loop.num_seeds=2", "loop.progress_bar=true", "loop.progress_every_s=0",
                  "eval.video_steps=0", cwd=root)
    return only_run(root), proc.stdout


@pytest.fixture(scope="module")
def trained(training):
    return training[0]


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
    # numbered in the job's step unit: env steps of both seeds after updates 4 and 6
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == [4 * 64 * 2, 6 * 64 * 2]
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["final_eval"]["per_seed_progress_median"]) == 2
    last = run / "eval" / "last-carolo_default"  # eval/<checkpoint>-<track>/
    assert Path(summary["final_eval"]["eval_dir"]).parts[-2:] == ("eval", last.name) and summary["final_eval"]["env_steps"] == 6 * 64 * 2
    assert {"summary.json", "seed0_failure_histogram.png", "seed1_trajectories.png", "rollout_seed0.gif"} <= {p.name for p in last.iterdir()}
    # the best periodic evaluation's checkpoint is kept beside the last, and both are evaluated
    best = [p for p in (run / "checkpoints" / "best").iterdir() if p.name.isdigit()]
    assert len(best) == 1 and "final_eval_best" in summary
    best_step = int(best[0].name)
    assert bool(summary["final_eval_best"].get("same_as_last")) == (best_step == 6 * 64 * 2)


def test_metrics_jsonl_writes_nan_as_null(trained):
    text = (trained / "metrics.jsonl").read_text()
    assert "NaN" not in text and '"nan"' not in text  # json.loads and pandas read numbers, not strings
    rows = [json.loads(line) for line in text.splitlines()]
    assert all(v is None or isinstance(v, (int, float, list)) for r in rows for v in r.values())


def test_rollout_gif_plays_in_real_time_for_the_whole_episode(trained):
    from PIL import Image

    gif = Image.open(trained / "eval" / "last-carolo_default" / "rollout_seed0.gif")
    assert gif.info["duration"] == 100  # ms per frame: one control period
    episodes = json.loads((trained / "eval" / "last-carolo_default" / "seed0_episodes.json").read_text())
    assert episodes["spawn"][0] == 0 and gif.n_frames == episodes["steps"][0]  # spawn 0's episode, to its end


def test_piped_output_shows_progress_stages_and_a_short_summary(training):
    run, out = training
    run = Path("runs") / run.name  # as printed: --runs is relative
    assert "Failed to import warp" not in out
    assert "ppo: 6 updates x 64 env steps (8 envs x 8 steps) = 384 env steps per seed, 2 seeds" in out
    assert "train: 0/768 env_steps; compiling the first chunk" in out
    lines = [line for line in out.splitlines() if line.startswith("train: update ")]
    assert len(lines) == 3 and all("env_steps/s" in line or "first chunk compiled" in line for line in lines[1:])
    assert lines[-1].startswith("train: update 6, 768/768 env_steps (100%)") and "eval: progress_median" in lines[-1]
    assert "evaluating checkpoint last (env_steps 768) on track carolo_default" in out
    assert f"written: {run / 'eval' / 'last-carolo_default'}/" in out
    report = out[out.index("done in "):]
    assert "last checkpoint (env_steps 768): progress median" in report and "files:" in report
    assert f"run directory   {run}/" in report and "eval (last)     eval/last-carolo_default/ (video: rollout_seed0.gif)" in report
    assert "summary.json" in report and "{" not in report  # no JSON dump
    assert len(report.splitlines()) < 20


def test_sweep_summary_reads_the_seeds_of_a_vmapped_run(trained, tmp_path):
    proc = mjxlab("sweep", "--summarise", str(trained), "--out", str(tmp_path), cwd=tmp_path)
    assert "| all runs | 1 | 2 |" in proc.stdout
    table = json.loads((tmp_path / "summary.json").read_text())
    assert [s["seed"] for s in table["seeds"]] == [0, 1]  # per-seed values from one run directory
    rows = read_jsonl(trained / "metrics.jsonl")
    assert [s["last eval/progress_median"] for s in table["seeds"]] == pytest.approx(rows[-1]["eval/progress_median_per_seed"])
    assert table["seeds"][0]["env steps"] == 6 * 64  # per seed, not summed over the two
    assert (tmp_path / "summary.png").exists()


def test_eval_cli_writes_its_own_folder_and_says_which_checkpoint(trained):
    training_eval = (trained / "eval" / "last-carolo_default" / "summary.json").read_text()
    proc = mjxlab("eval", str(trained), "--no-video", "--checkpoint", "best", cwd=trained.parent.parent)
    best = trained / "eval" / "best-carolo_default"  # as printed: under the run directory given
    step = json.loads((trained / "summary.json").read_text())["final_eval_best"].get("env_steps")
    assert f"evaluating checkpoint best (env_steps {step:,}) on track carolo_default" in proc.stdout
    assert f"written: {best}/" in proc.stdout and f"summary: {best / 'summary.json'}" in proc.stdout
    summary = json.loads((best / "summary.json").read_text())
    assert summary["episodes"] == 2 * 12 and 0.0 < summary["progress_median"] <= 1.0 and summary["checkpoint"] == "best"
    assert (trained / "eval" / "last-carolo_default" / "summary.json").read_text() == training_eval  # not overwritten


def test_configs_are_listed_and_shown_resolved(tmp_path, capsys, monkeypatch):
    from mjxlab import cli

    monkeypatch.chdir(tmp_path)  # the repository's configs/ are found from anywhere
    assert cli.main(["configs"]) == 0
    listing = capsys.readouterr().out
    assert "lane_keeping_quick.yaml" in listing and "ppo_point_mass.yaml" in listing and "--show" in listing
    quick = Path(__file__).resolve().parents[1] / "configs" / "lane_keeping_quick.yaml"
    assert cli.main(["train", str(quick), "ppo.num_envs=32", "--show"]) == 0
    out = capsys.readouterr().out
    shown = __import__("yaml").safe_load(out)
    assert shown["ppo"]["num_envs"] == 32 and shown["ppo"]["gamma"] == 0.995  # overrides and defaults
    key, value = out.splitlines()[0].split("(e.g. ")[1].rstrip(")").split("=")  # the example names a key of this config
    node = shown
    for part in key.split("."):
        node = node[part]
    assert str(node) == value
    assert shown["loop"]["best_metric"] == "eval/progress_median"
    assert not (tmp_path / "runs").exists()


def test_kill_then_resume_continues_from_the_last_checkpoint(tmp_path):
    cmd = [sys.executable, "-m", "mjxlab.cli", "train", str(TINY), "ppo.total_env_steps=1280", "loop.checkpoint_every_chunks=1", "loop.eval_every_chunks=0"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 400
    run = None
    while time.time() < deadline:
        runs = list((tmp_path / "runs").glob("*")) if (tmp_path / "runs").exists() else []
        if runs and any(p.name.isdigit() and int(p.name) >= 4 * 64 for p in (runs[0] / "checkpoints").iterdir()):
            run = runs[0]
            break
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert run is not None, "no checkpoint appeared"
    last_ckpt = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())  # env steps
    last_update = last_ckpt // 64
    before = [r["update"] for r in read_jsonl(run / "metrics.jsonl") if r["env_steps"] <= last_ckpt]
    # the kill may fall between the last checkpoint and its metrics row: the resume puts that row back
    assert last_update < 20 and before in (list(range(2, last_update + 1, 2)), list(range(2, last_update - 1, 2)))
    out = mjxlab("train", "--resume", str(run), cwd=tmp_path)
    assert "resumed from" in out.stdout and f"at env_steps {last_ckpt} (update {last_update})" in out.stdout
    updates = [r["update"] for r in read_jsonl(run / "metrics.jsonl")]
    # same step counter, metrics continue without gaps or duplicates, to the end of the budget
    assert updates == list(range(2, 21, 2))  # (eval_every_chunks=0: no baseline row)


def test_nan_stops_the_run_with_a_clear_error_and_keeps_the_last_good_checkpoint(tmp_path):
    proc = mjxlab("train", str(TINY), "ppo.inject_nan_at_update=4", "loop.checkpoint_every_chunks=1", cwd=tmp_path, check=False)
    assert proc.returncode == 3
    assert "non-finite values after env_steps 384" in proc.stderr and "last good checkpoint" in proc.stderr
    run = only_run(tmp_path)
    kept = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [2 * 64, 4 * 64]  # update 5 (the poisoned one, in the chunk ending at 6) was never saved


def test_mjx_without_warp_prints_nothing_through_the_cli():
    # `mujoco.mjx` prints "Failed to import warp" on import when the optional warp-lang is missing
    # (a fresh `pip install -e .`); the CLI imports it quietly. Simulated here: warp made unimportable.
    code = ("import sys; sys.modules['warp'] = None\n"
            "from mjxlab import cli; cli.import_mjx_quietly()\n"
            "import mujoco.mjx.warp as w; print('warp installed:', w.WARP_INSTALLED)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == "warp installed: False\n"  # MJX did try warp, and said nothing


def test_the_last_checkpoint_listed_is_the_newest_step_across_phases(tmp_path):
    """Phases keep checkpoints/<phase>/<step> on one step counter; the report names the newest
    (it once named the alphabetically last phase's: e2e_warmup/1750 after e2e_refine/17120)."""
    from types import SimpleNamespace

    from mjxlab.cli import run_files

    for phase, step in (("e2e_joint", 14000), ("e2e_refine", 17120), ("e2e_warmup", 1750), ("best", 99999)):
        (tmp_path / "checkpoints" / phase / str(step)).mkdir(parents=True)
    run = SimpleNamespace(path=tmp_path, checkpoints=tmp_path / "checkpoints", eval=tmp_path / "eval")
    assert dict(run_files(run, {}))["checkpoint"] == "checkpoints/e2e_refine/17120 (last)"

"""Sweeps: the job array through submitit's local executor on the tiny config (one run directory
per job, each resumable), and `mjxlab sweep --summarise` over vmapped and per-job runs."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mjxlab import cli
from mjxlab.config import ConfigError
from mjxlab.run import sweep

TINY = Path(__file__).parent / "configs" / "tiny.yaml"
# one update, one chunk, short evaluations: what a job does, as cheaply as it can be done
CHEAP = ["ppo.total_env_steps=64", "ppo.updates_per_chunk=1", "ppo.unroll_update=false", "ppo.num_epochs=1",
         "loop.eval_every_chunks=0", "eval.max_steps=10", "eval.video_steps=2"]


def fake_run(path: Path, seed: int, num_seeds: int, lr: float, curves: list[list[float]] | None, aggregate: list[float] | None = None,
             final: list[float] | None = None) -> Path:
    """A run directory as training leaves it: config, metrics rows (env steps summed over seeds), summary."""
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(yaml.safe_dump({"task": "lane_keeping", "ppo": {"learning_rate": lr},
                                                      "loop": {"seed": seed, "num_seeds": num_seeds, "devices": 0}}))
    points = len(curves[0]) if curves else len(aggregate)
    rows = []
    for i in range(points):
        row = {"env_steps": 100 * i * num_seeds, "update": i, "wall_clock_s": 10.0 * i}
        if curves and num_seeds > 1:
            row["eval/progress_median_per_seed"] = [c[i] for c in curves]
            row["eval/progress_median"] = float(np.median([c[i] for c in curves]))
        elif curves:
            row["eval/progress_median"] = curves[0][i]
        else:
            row["eval/progress_median"] = aggregate[i]
        rows.append(row)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if final is not None:
        (path / "summary.json").write_text(json.dumps({"train_wall_clock_s": 42.0, "final_eval": {"per_seed_progress_median": final}}))
    return path


def test_summarise_collects_vmapped_and_per_job_runs_into_one_table_and_plot(tmp_path, capsys):
    vmapped = fake_run(tmp_path / "vmapped", 0, 3, 1e-3, [[0.0, 0.2, 0.4], [0.0, 0.4, 0.6], [0.0, 0.6, 0.8]], final=[0.5, 0.7, 0.9])
    jobs = tmp_path / "lane-sweep-20261214-120000"
    fake_run(jobs / "seed3", 3, 1, 1e-3, [[0.0, 0.1, 0.2]], final=[0.3])
    fake_run(jobs / "seed4", 4, 1, 1e-3, [[0.0, 0.3, 1.0]])  # still running: no summary.json yet
    (jobs / "seed5").mkdir()
    (jobs / "seed5" / "config.yaml").write_text((jobs / "seed4" / "config.yaml").read_text())  # prepared, not started
    fake_run(tmp_path / "lr-old", 0, 2, 1e-2, None, aggregate=[0.0, 0.5, 0.9])  # logged only the seeds' median
    out = tmp_path / "summary"
    assert cli.main(["sweep", "--summarise", str(vmapped), str(jobs), str(tmp_path / "lr-*"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| ppo.learning_rate=0.001 | 3 | 5 |" in printed and "| ppo.learning_rate=0.01 | 1 | 2 |" in printed
    table = json.loads((out / "summary.json").read_text())
    base, other = table["groups"]
    # last values of the five seeds: 0.4, 0.6, 0.8 (vmapped), 0.2 and 1.0 (one per job)
    assert base["last eval/progress_median"] == pytest.approx({"median": 0.6, "q25": 0.4, "q75": 0.8})
    assert base["final progress_median"] == pytest.approx({"median": 0.6, "q25": 0.45, "q75": 0.75})  # the 4 finished
    assert base["env steps per seed"] == 200
    assert other["last eval/progress_median"]["median"] == pytest.approx(0.9)
    assert table["not_started"] == [str((jobs / "seed5").resolve())]
    with open(out / "summary.csv") as f:
        seeds = sorted((row["group"], int(row["seed"])) for row in csv.DictReader(f))
    assert seeds == [("ppo.learning_rate=0.001", s) for s in (0, 1, 2, 3, 4)] + [("ppo.learning_rate=0.01", s) for s in (0, 1)]
    assert (out / "summary.png").stat().st_size > 10_000 and (out / "summary.md").read_text().startswith("## Sweep summary")


def test_seed_band_is_the_median_and_iqr_across_curves():
    x, mid, lo, hi = sweep.seed_band([(np.array([0, 1, 2]), np.array([0.0, 1.0, 2.0])), (np.array([0, 2]), np.array([0.0, 4.0])),
                                      (np.array([0, 1, 2]), np.array([0.0, 3.0, 3.0]))])
    np.testing.assert_allclose(x, [0, 1, 2])
    np.testing.assert_allclose(mid, [0.0, 2.0, 3.0])  # the second curve interpolated to 2.0 at x=1
    np.testing.assert_allclose(lo, [0.0, 1.5, 2.5])
    np.testing.assert_allclose(hi, [0.0, 2.5, 3.5])


def test_job_groups_and_launcher_errors_are_clear(tmp_path, monkeypatch):
    assert sweep.seed_groups([0, 1, 2, 3, 4], 2) == [[0, 1], [2, 3], [4]]
    with pytest.raises(ConfigError, match="must be consecutive"):
        sweep.seed_groups([0, 2, 3], 2)
    monkeypatch.setattr(sweep.shutil, "which", lambda name: None)
    with pytest.raises(ConfigError, match="needs SLURM .* --launcher submitit-local"):
        sweep.launch(None, [0, 1], "slurm", tmp_path, "x")
    assert not any(tmp_path.iterdir())  # nothing prepared before the check
    with pytest.raises(ConfigError, match="give --seeds"):
        cli.cmd_sweep(cli.build_parser().parse_args(["sweep", str(TINY)]))


def test_a_preempted_job_requeues_the_same_resumable_call():
    delayed = sweep.TrainRun().checkpoint("runs/x/seed3")  # what submitit calls on preemption / timeout
    assert isinstance(delayed.function, sweep.TrainRun) and delayed.args == ("runs/x/seed3",)


def test_each_job_gets_its_own_run_directory_and_config(tmp_path):
    from dataclasses import dataclass, field

    from mjxlab.run.loop import LoopConfig

    @dataclass(frozen=True)
    class Config:
        task: str = "toy"
        loop: LoopConfig = field(default_factory=LoopConfig)

    cfg = Config()
    sweep_dir, runs = sweep.prepare_runs(cfg, [[0, 1], [2], [5, 6]], tmp_path, "tiny")
    assert sweep_dir.name.startswith("tiny-sweep-") and (sweep_dir / "base_config.yaml").exists()
    assert [r.path.name for r in runs] == ["seeds0-1", "seed2", "seeds5-6"]
    loops = [yaml.safe_load((r.path / "config.yaml").read_text())["loop"] for r in runs]
    assert [(c["seed"], c["num_seeds"]) for c in loops] == [(0, 2), (2, 1), (5, 2)]


def test_submitit_local_job_array_trains_a_resumable_run_directory(tmp_path):
    # One job: each costs a full (tiny) lane-keeping compile, and submitit's local executor starts
    # every job of an array at once; the array of several is the same call (see the test above).
    proc = subprocess.run([sys.executable, "-m", "mjxlab.cli", "sweep", str(TINY), *CHEAP, "--seeds", "3", "--launcher", "submitit-local",
                           "--time-min", "15", "--slurm-param", "slurm_account=validated_only", "--name", "tiny"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    (sweep_dir,) = (tmp_path / "runs").iterdir()
    record = json.loads((sweep_dir / "sweep.json").read_text())
    assert record["launcher"] == "submitit-local" and record["failed"] == []
    (job,) = record["jobs"]
    run = Path(job["run_dir"])
    assert job["seeds"] == [3] and run == sweep_dir / "seed3"
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert (cfg["loop"]["seed"], cfg["loop"]["num_seeds"]) == (3, 1)
    assert (run / "checkpoints" / "64").is_dir() and (run / "summary.json").exists()  # resumable: `mjxlab train --resume RUN`
    assert (sweep_dir / "submitit" / f"{job['job_id']}_0_log.out").exists()
    assert cli.main(["sweep", "--summarise", str(sweep_dir)]) == 0
    table = json.loads((sweep_dir / "summary.json").read_text())
    assert [s["seed"] for s in table["seeds"]] == [3] and table["seeds"][0]["env steps"] == 64
    assert 0.0 <= table["seeds"][0]["final progress_median"] <= 1.0

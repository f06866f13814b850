"""Every registered job, tiny: train (stopped by its time limit after the first chunk, as a kill
would stop it) -> resume to the end -> eval -> export (where the job exports), through the
job interface the CLI uses (`mjxlab.jobs`); and the CLI refusing an option by name.

A job's tiny config: `tiny_overrides()` on the job module (the documented hook, see
mjxlab/jobs.py) or, for the jobs that predate it, the existing tiny presets below.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from mjxlab import cli, jobs, registry
from mjxlab import config as config_lib
from mjxlab.run.checkpoint import Checkpointer
from mjxlab.run.rundir import RunDir

REPO = Path(__file__).resolve().parents[1]
PRESETS = {  # task -> (config file, overrides): the suite's tiny configs of the jobs that have no hook
    "lane_keeping": (REPO / "tests" / "configs" / "tiny.yaml", []),
    "act_arm": (REPO / "configs" / "act_arm_quick.yaml", [
        "env.camera.height=48", "env.camera.width=64", "model.image_height=48", "model.image_width=64",
        "model.backbone_width=8", "model.d_model=32", "model.n_heads=4", "model.latent_dim=8", "model.chunk_size=8",
        "demos.num_episodes=2", "demos.batch=2", "train.steps=6", "train.log_every=2", "train.checkpoint_every=2",
        "train.batch_size=4", "eval.trials_per_zone=1", "eval.replay_episodes=2", "eval.batch=4"]),
    "field_graph": (REPO / "configs" / "field_graph_quick.yaml", [
        f"train.{p}.{k}={v}" for p in ("phase1", "phase2", "phase3a", "phase3b") for k, v in (("steps", 4), ("log_every", 2), ("checkpoint_every", 2))
    ] + ["eval.scenes=16", "eval.query_scenes=1"]),
}  # fmt: skip


def tiny_config(task: str):
    cfg = jobs.tiny_config(task)
    if cfg is not None:
        return cfg
    if task not in PRESETS:
        pytest.fail(f"job {task!r} has no tiny config: give its module a `tiny_overrides()` (see mjxlab/jobs.py)")
    path, overrides = PRESETS[task]
    return config_lib.load_config(path, overrides)


def time_limit_key(cfg, prefix: str = "") -> str:
    """The dotted key of the job's `time_limit_s` (every job has one: the host loop's)."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "time_limit_s":
            return prefix + f.name
        if dataclasses.is_dataclass(value):
            found = time_limit_key(value, f"{prefix}{f.name}.")
            if found:
                return found
    return ""


def with_override(cfg, item: str):
    return config_lib.build(type(cfg), config_lib.to_dict(cfg), [item])


def checkpoint_steps(run: RunDir) -> list[int]:
    steps = []
    for directory in [run.checkpoints, *[p for p in run.checkpoints.iterdir() if p.is_dir() and not p.name.isdigit()]]:
        ckpt = Checkpointer(directory)
        steps += ckpt.steps()
        ckpt.close()
    return sorted(steps)


def step_unit(rows: list[dict]) -> str:
    units = {k for r in rows for k in ("env_steps", "optimizer_steps", "samples") if k in r}
    assert len(units) == 1, f"every row carries the job's one step unit, got {units}"
    return units.pop()


@pytest.mark.parametrize("task", sorted(registry.JOBS))
def test_every_job_trains_resumes_evaluates_and_exports(task, tmp_path):
    cfg = tiny_config(task)
    key = time_limit_key(cfg)
    assert key, f"{task}: its config has no time_limit_s"
    run = RunDir.create(tmp_path, task, cfg)

    # 1. stopped by the time limit after the first chunk, with a checkpoint there
    first = jobs.train(with_override(cfg, f"{key}=1e-6"), run)
    assert first.get("stopped_at_time_limit_s") == 1e-6
    rows = run.read_metrics()
    unit = step_unit(rows)
    stopped_at = max(r[unit] for r in rows)
    assert checkpoint_steps(run)[-1] == stopped_at > 0

    # 2. resumed: continues from that checkpoint to the end, rows without gaps or repeats
    summary = jobs.train(cfg, run, resume=True)
    assert "stopped_at_time_limit_s" not in summary
    rows = run.read_metrics()
    for phase in dict.fromkeys(r.get("phase", "") for r in rows):
        steps = [r[unit] for r in rows if r.get("phase", "") == phase]
        assert steps == sorted(set(steps)), (phase, steps)
    final = max(r[unit] for r in rows)
    assert final > stopped_at and final == checkpoint_steps(run)[-1]
    expected = EXPECTED_TOTAL.get(task)
    if expected is not None:
        assert final == expected(cfg), (unit, final)
    assert all(v is None or math.isfinite(v) for r in rows for v in r.values() if isinstance(v, float))
    assert (run.path / "summary.json").is_file()

    # 3. eval, with the job's own request (what `mjxlab eval RUN` builds with no options)
    request_cls = jobs.eval_request_class(task)
    assert [f.name for f in dataclasses.fields(request_cls)].count("checkpoint") == 1
    result = jobs.evaluate(run, request_cls())
    assert result and any(run.eval.iterdir())

    # 4. export, where the job exports
    if task in registry.EXPORTERS:
        out = tmp_path / f"{task}.onnx"
        report = jobs.export(run, jobs.export_request_class(task)(out=str(out)))
        assert out.is_file() and report["fp32_parity_ok"], report
        assert json.loads(out.with_suffix(".parity.json").read_text())["fp32_parity_ok"]
    else:
        with pytest.raises(config_lib.ConfigError, match="export nothing"):
            jobs.export_request_class(task)


EXPECTED_TOTAL = {  # the step count a finished tiny run reaches, in its unit
    "lane_keeping": lambda cfg: cfg.ppo.total_env_steps * cfg.loop.num_seeds,  # tiny: a whole number of chunks
    "act_arm": lambda cfg: cfg.train.steps,
    "field_graph": lambda cfg: sum(getattr(cfg.train, p).steps for p in ("phase1", "phase2", "phase3a", "phase3b")),
}


def test_the_cli_refuses_an_option_the_job_lacks_by_name_and_lists_its_own(tmp_path, capsys):
    cfg = tiny_config("act_arm")
    run = RunDir.create(tmp_path, "act", cfg)  # no training needed: the request is refused first
    assert cli.main(["eval", str(run.path), "--track", "x.json"]) == 2
    err = capsys.readouterr().err
    assert "act_arm eval takes no --track; it takes --checkpoint, --trials-per-zone" in err
    assert cli.main(["export", str(run.path), "--out", "a.onnx", "--quantize", "int8"]) == 2
    assert "act_arm export takes no --quantize; it takes --out, --opset, --checkpoint" in capsys.readouterr().err
    assert cli.main(["eval", str(run.path), "--help"]) == 0
    shown = capsys.readouterr().out
    assert "--trials-per-zone" in shown and "--control-hz" in shown and "--track" not in shown
    assert cli.main(["eval", str(run.path / "checkpoints" / "7"), "--seeds", "3"]) == 2  # no prefix matching of --seed
    assert "act_arm eval takes no --seeds" in capsys.readouterr().err

"""`mjxlab export` of a lane policy: contract, metadata, parity, int8, and its robot-side clients.

One model (conftest `exported`) serves every test: a tiny run exported through `export_run`.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from _tiny_export import EVAL_STEPS, OBS_MEAN, OBS_VAR, REPO
from mjxlab_deploy.contract import ContractError
from mjxlab_deploy.lane_policy import LanePolicy

LANE_META_KEYS = ("steering_limit_deg", "forward_speed_mm_s", "control_period_ms", "preprocessing",
                  "obs_normalization", "obs_normalization_in_graph", "config_hash", "commit", "contract")


def _track(cfg) -> Path:
    from mjxlab.tasks.lane_keeping.env import resolve_track

    return resolve_track(cfg.env.track)


# ----- the model and its parity report -------------------------------------------------------
def test_parity_report_recorded_observations_and_closed_loop(exported):
    run, cfg, out, report = exported
    assert json.loads(out.with_suffix(".parity.json").read_text()) == json.loads(json.dumps(report))
    assert report["opset"] == 17
    assert report["observations"] >= 1000
    assert report["max_abs_diff_mu_u"] <= 1e-5 and report["fp32_parity_ok"]
    cl = report["closed_loop"]
    from mjxlab_deploy.lanesim import LaneSim

    assert cl["spawns"] == len(LaneSim.from_track_file(_track(cfg)).spawns) == len(cl["onnx_progress"])
    assert cl["max_steps"] == cfg.eval.max_steps == EVAL_STEPS
    assert abs(cl["jax_progress_mean"] - cl["onnx_progress_mean"]) <= 0.02 and cl["ok"]
    assert cl["onnx_progress_mean"] > 0
    assert report["latency_fp32_1thread"]["p50_ms"] > 0


def test_a_policy_that_matches_the_driver_on_every_frame_shares_its_loop_and_one_that_differs_is_driven_alone():
    from mjxlab.export.lane import drive_sim

    track, limit, steps = "default", 90.0, 40
    by_brightness = lambda f: 30 if f.mean() > 128 else -30  # noqa: E731 - reads the frame
    twin = lambda f: 30 if f.mean() > 128 else -30  # noqa: E731 - the same commands
    straight = lambda f: 0  # noqa: E731
    progress, redriven = drive_sim({"lead": by_brightness, "twin": twin, "straight": straight}, track, limit, steps)
    alone, _ = drive_sim({"straight": straight}, track, limit, steps)
    assert redriven == {"twin": 0, "straight": len(progress["lead"])}
    assert progress["twin"] == progress["lead"]
    assert progress["straight"] == alone["straight"] != progress["lead"]


def test_model_is_contract_valid_opset_17(exported):
    _, _, out, report = exported
    model = onnx.load(str(out))
    onnx.checker.check_model(model, full_check=True)
    # every intermediate value typed: the cause of onnx_ir's "value type for shape [1] is not known" warnings
    assert all(v.type.WhichOneof("value") for v in model.graph.value_info)
    assert report["files"] == [str(out), str(out.with_suffix(".parity.json")), report["int8"]["model"]]  # what export names as written
    assert {o.domain or "ai.onnx": o.version for o in model.opset_import}["ai.onnx"] == 17
    (obs,) = model.graph.input
    dims = obs.type.tensor_type.shape.dim
    assert obs.name == "obs" and obs.type.tensor_type.elem_type == TensorProto.FLOAT
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [1, 120, 160]
    assert [o.name for o in model.graph.output] == ["mu_u", "std_u", "value"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no MetadataWarning: nothing defaulted
        policy = LanePolicy(out)
    mu, std, value = policy.infer(np.random.default_rng(0).random((3, 1, 120, 160), dtype=np.float32))
    assert mu.shape == std.shape == value.shape == (3, 1) and mu.dtype == np.float32
    assert np.all(std > 0)


def test_metadata_props(exported):
    from mjxlab import config as config_lib

    _, cfg, out, _ = exported
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert set(LANE_META_KEYS) <= set(meta), sorted(set(LANE_META_KEYS) - set(meta))
    assert float(meta["steering_limit_deg"]) == cfg.env.steer_limit_end_deg
    assert float(meta["forward_speed_mm_s"]) == cfg.env.forward_speed_mm_s
    assert float(meta["control_period_ms"]) == cfg.env.control_period_ms
    assert meta["preprocessing"] == "gray_u8_div255_nchw" and meta["contract"] == "lane-v1"
    # the normalisation is folded into the graph, so the runtime applies none beyond u8/255
    assert meta["obs_normalization"] == "none"
    folded = json.loads(meta["obs_normalization_in_graph"])
    assert folded["mean"] == pytest.approx(OBS_MEAN, abs=1e-6)
    assert folded["std"] == pytest.approx(np.sqrt(OBS_VAR + 1e-8), abs=1e-6)
    assert meta["config_hash"] == config_lib.config_hash(cfg)
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    assert meta["commit"].removesuffix("-dirty") == head


# ----- models that break the contract ----------------------------------------------------------
def _rename(graph: onnx.GraphProto, old: str, new: str) -> None:
    for node in graph.node:
        node.output[:] = [new if o == old else o for o in node.output]
        node.input[:] = [new if i == old else i for i in node.input]
    for out in graph.output:
        if out.name == old:
            out.name = new


def renamed_output(model):
    _rename(model.graph, "mu_u", "steering")
    return model, 17, ["output 'mu_u' missing", "'steering'"]


def wrong_shape(model):
    _rename(model.graph, "mu_u", "mu_inner")
    model.graph.output[0].name = "mu_u"
    model.graph.node.append(helper.make_node("Concat", ["mu_inner", "mu_inner"], ["mu_u"], axis=1))
    model.graph.output[0].type.tensor_type.shape.dim[1].dim_value = 2
    return model, 17, ["output 'mu_u'", "[N,2]", "contract needs [N,1]"]


def float64(model):
    for out in model.graph.output:
        name = out.name
        _rename(model.graph, name, name + "_f32")
        out.name = name
        out.type.tensor_type.elem_type = TensorProto.DOUBLE
        model.graph.node.append(helper.make_node("Cast", [name + "_f32"], [name], to=TensorProto.DOUBLE))
    return model, 17, ["output 'mu_u' has dtype float64", "needs float32"]


def opset_runtime_lacks(model):
    lacking = onnx.defs.onnx_opset_version() + 2  # beyond what onnx (and this onnxruntime) knows
    for o in model.opset_import:
        if o.domain in ("", "ai.onnx"):
            o.version = lacking
    return model, lacking, [f"opset {lacking}", "onnxruntime", "supports up to opset"]


BROKEN = {f.__name__: f for f in (renamed_output, wrong_shape, float64, opset_runtime_lacks)}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_model_fails_export_and_runtime_with_a_message_that_says_which(exported, tmp_path, case):
    from mjxlab.export import contract, lane

    _, _, out, _ = exported
    model, opset, needles = BROKEN[case](onnx.load(str(out)))
    with pytest.raises(ContractError) as err:
        contract.check_model(model, opset)
    for needle in needles:
        assert needle in str(err.value), f"export path, {case}: {needle!r} not in {err.value}"
    target = tmp_path / "broken_export.onnx"
    with pytest.raises(ContractError):
        lane.write_checked(model, target, opset)
    assert not target.exists()  # a rejected export leaves no model for a robot to pick up
    onnx.save(model, tmp_path / "broken.onnx")
    with pytest.raises(ContractError) as err:
        LanePolicy(tmp_path / "broken.onnx")
    for needle in needles:
        assert needle in str(err.value), f"runtime, {case}: {needle!r} not in {err.value}"


def test_policy_trained_off_the_contract_resolution_is_refused(exported):
    from dataclasses import replace

    from mjxlab.export import lane
    from mjxlab.tasks.lane_keeping.job import restore_policy

    run, cfg, _, _ = exported
    params, stats = restore_policy(run, cfg)
    bad = replace(cfg, env=replace(cfg.env, camera=replace(cfg.env.camera, width=50, height=50)))
    with pytest.raises(ContractError, match="50x50.*120x160"):
        lane.policy_function(bad, params, stats)


# ----- int8 --------------------------------------------------------------------------------------
def test_int8_report(exported):
    _, _, out, report = exported
    q = report["int8"]
    for key in ("model", "p99_abs_diff_steering_deg", "max_abs_diff_steering_deg", "latency_int8_1thread",
                "progress", "progress_mean", "abs_diff_mean_progress_vs_fp32", "latency_gain", "keep"):
        assert key in q, key
    assert set(q["latency_int8_1thread"]) == {"p50_ms", "p99_ms"} and q["latency_gain"] > 0
    assert len(q["progress"]) == report["closed_loop"]["spawns"]
    path = Path(q["model"])
    assert path.is_file()
    if q["keep"]:
        assert path.name == "policy.int8.onnx"
        assert q["p99_abs_diff_steering_deg"] <= 2.0 and q["abs_diff_mean_progress_vs_fp32"] <= 0.02
        policy = LanePolicy(path)
        assert policy.metadata["quantization"].startswith("int8")
        assert policy.metadata["config_hash"] == LanePolicy(out).metadata["config_hash"]
    else:  # rejected: kept for inspection, but not as a *.onnx a robot's model switch would offer
        assert path.name.endswith(".onnx.rejected")


# ----- the robot runner in the simulator vs `mjxlab eval` ------------------------------------------
def _eyebot_cmd() -> list[str]:
    script = Path(sys.executable).parent / "mjxlab-eyebot"
    if script.is_file():
        return [str(script)]
    found = shutil.which("mjxlab-eyebot")
    return [found] if found else [sys.executable, "-m", "mjxlab_deploy.eyebot.runner"]


def test_eyebot_sim_completes_episodes_and_matches_mjxlab_eval(exported, tmp_path):
    from mjxlab.tasks.lane_keeping import job

    run, cfg, out, report = exported
    telemetry, summary = tmp_path / "telemetry.csv", tmp_path / "summary.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "deploy"), os.environ.get("PYTHONPATH", "")]))
    # DR off and deterministic on both sides: eval.randomization=false, the sim's defaults; the
    # runner sweeps the spawn catalogue in order (episode k at spawn k), as eval's catalogue does
    proc = subprocess.run(
        [*_eyebot_cmd(), "--onnx", str(out), "--sim", str(_track(cfg)), "--mode", "eval",
         "--max-steps", str(cfg.eval.max_steps), "--telemetry", str(telemetry), "--summary", str(summary), "--no-lcd-frames"],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    episodes = json.loads(summary.read_text())["episodes"]
    assert len(episodes) == report["closed_loop"]["spawns"]
    assert all(e["reason"] in ("done", "budget") and e["steps"] > 0 and e["progress"] is not None for e in episodes)
    with telemetry.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == sum(e["steps"] for e in episodes)
    assert {"capture_ms", "preprocess_ms", "inference_ms", "actuation_ms", "period_ms", "jitter_ms"} <= set(rows[0])
    assert all(float(r["inference_ms"]) > 0 for r in rows) and any(int(r["steer_cmd"]) != 0 for r in rows)
    runner_progress = [e["progress"] for e in episodes]
    # the runner's loop is the export's closed loop, in sim time: identical per episode
    assert runner_progress == pytest.approx(report["closed_loop"]["onnx_progress"], abs=1e-9)

    assert not cfg.eval.randomization and cfg.eval.seeds == 1
    evaluation = job.evaluate(run, job.EvalRequest(seeds=1, video=False))  # what `mjxlab eval RUN --seeds 1 --no-video` runs
    per_episode = json.loads((Path(evaluation["eval_dir"]) / "seed0_episodes.json").read_text())
    assert per_episode["spawn"] == list(range(len(episodes)))  # the same catalogue, same order
    print(f"runner mean progress {np.mean(runner_progress):.4f}, mjxlab eval {evaluation['progress_mean']:.4f}")
    assert abs(float(np.mean(runner_progress)) - evaluation["progress_mean"]) <= 0.05, (runner_progress, per_episode["progress"])


# ----- the seed's own deploy script as a client ---------------------------------------------------
class RobiosBytesCamera:
    """The simulated `eye` with RoBIOS's camera type: CAMGetGray returns bytes."""

    def __init__(self, eye):
        self.eye = eye

    def __getattr__(self, name):
        return getattr(self.eye, name)

    def CAMGetGray(self):
        return self.eye.CAMGetGray().tobytes()


def test_seed_runonnxmodel_calls_drive_our_model(exported):
    """Seed 004, Appendix D (`runONNXModel.py`), reproduced call for call on our file, unmodified.

    Its ONNX use: `InferenceSession(path, providers=["CPUExecutionProvider"])`; outputs must include
    {mu_u, std_u, value}; per frame `CAMGetGray()` bytes -> uint8 -> reshape(120, 160) -> float32 / 255
    -> [1,1,120,160]; `sess.run(["mu_u", "std_u", "value"], {"obs": obs})`; `float(mu_u[0, 0])`;
    eval mode steers `int(clip(tanh(mu) * limit, -limit, limit))` via VWSetSpeed(150, cmd) and waits
    OSWait(100). Here the `eye` is our simulated HAL, the limit the operator's `--limit-deg` set to
    the model's metadata; the result must equal our runtime's commands and the export's closed loop.
    """
    import onnxruntime as ort

    from mjxlab_deploy.hal.sim_eye import SimEye
    from mjxlab_deploy.lanesim import LaneSim

    _, cfg, out, report = exported
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert {"mu_u", "std_u", "value"}.issubset({o.name for o in sess.get_outputs()})
    limit = float(sess.get_modelmeta().custom_metadata_map["steering_limit_deg"])  # the operator's --limit-deg

    ours = LanePolicy(out)
    sim = LaneSim.from_track_file(_track(cfg))
    eye = RobiosBytesCamera(SimEye(sim))
    spawn = 0
    sim.reset(spawn)
    eye.CAMInit(eye.QQVGA)
    commands, our_commands = [], []
    for _ in range(EVAL_STEPS):
        if sim.episode_done:
            break
        assert eye.KEYRead() == eye.NOKEY
        frame = eye.CAMGetGray()
        assert isinstance(frame, bytes)
        eye.LCDImageGray(frame)
        obs = (np.frombuffer(frame, dtype=np.uint8).reshape(120, 160).astype(np.float32) / 255.0)[np.newaxis, np.newaxis, :, :]
        assert not (0 < eye.PSDGet(eye.PSD_FRONT) < 150)
        mu_u, std_u, _value = sess.run(["mu_u", "std_u", "value"], {"obs": obs})
        mu, _std = float(mu_u[0, 0]), float(std_u[0, 0])
        cmd = int(np.clip(np.tanh(mu) * limit * 1.0, -limit * 1.0, limit * 1.0))
        commands.append(cmd)
        our_commands.append(ours.act(ours.preprocess(frame)).steer_cmd)
        eye.VWSetSpeed(150, cmd)
        eye.OSWait(100)
    eye.VWSetSpeed(0, 0)
    assert commands == our_commands and any(c != 0 for c in commands)
    assert sim.progress == pytest.approx(report["closed_loop"]["onnx_progress"][spawn], abs=1e-9)


def test_mjx_physics_drives_the_kinematic_twins_policy_the_same_and_a_bad_backend_is_named(exported):
    """`mjxlab eval RUN --backend mjx`: the tiny run (trained on the kinematic twin) under MJX
    contacts and wheel servos. Per episode the same progress: the MJX robot follows its commands as
    the twin does (before its casters and wheel inertia were fixed it turned at a fraction of them)."""
    from mjxlab.config import ConfigError
    from mjxlab.tasks.lane_keeping import job

    run, cfg, _, _ = exported
    assert cfg.env.backend == "kinematic"
    twin = job.evaluate(run, job.EvalRequest(seeds=1, video=False))
    mjx = job.evaluate(run, job.EvalRequest(seeds=1, video=False, backend="mjx"))
    assert Path(mjx["eval_dir"]).name.endswith("-x1-mjx") and Path(mjx["eval_dir"]) != Path(twin["eval_dir"])
    progress = [json.loads((Path(e["eval_dir"]) / "seed0_episodes.json").read_text())["progress"] for e in (twin, mjx)]
    print("progress kinematic", np.round(progress[0], 3), "mjx", np.round(progress[1], 3))
    np.testing.assert_allclose(progress[1], progress[0], atol=0.02)
    with pytest.raises(ConfigError, match="--backend 'mujoco'"):
        job.evaluate(run, job.EvalRequest(seeds=1, video=False, backend="mujoco"))

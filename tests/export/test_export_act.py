"""`mjxlab export` of an ACT arm policy (contract, metadata, parity), and the seed-001 loop closed
on loopback: the arm server on the exported model, the Pi client driving the MJX sim HAL.

One tiny run and one sim arm (module scope, one MJX compilation) serve every test.
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from _tiny_act_export import ACTION_MEAN_DEG, CHUNK, HEIGHT, SIM_OPTIONS, WIDTH, make_tiny_act_run

HOME = np.full(5, 90.0)
ARM_META_KEYS = ("contract", "chunk_size", "image_height", "image_width", "joint_limits_deg", "control_hz", "home_deg",
                 "joint_names", "preprocessing", "normalization", "image_normalization_in_graph",
                 "joint_normalization_in_graph", "config_hash", "commit", "producer")


@pytest.fixture(scope="module")
def sim_arm():
    """The MJX arm, built the way `mjxlab-arm-client --sim-factory ... --sim-option ...` builds it."""
    from mjxlab_deploy.arm.client import build_parser, make_arm

    argv = ["--hal", "sim", "--sim-factory", "mjxlab.tasks.arm.sim_hal:make"]
    for option in SIM_OPTIONS:
        argv += ["--sim-option", option]
    return make_arm(build_parser().parse_args(argv), np.array([[0.0, 180.0]] * 5), HOME)


@pytest.fixture(scope="module")
def act_exported(tmp_path_factory, sim_arm):
    """(run, cfg, model path, parity report, recorded frames), exported through `export_run`."""
    from mjxlab.export import act as act_export

    run, cfg, frames = make_tiny_act_run(tmp_path_factory.mktemp("act_export"), sim_arm)
    out = run.export / "act.onnx"
    return run, cfg, out, act_export.export_run(run, out=out), frames


# ----- the model and its parity report -------------------------------------------------------
def test_parity_report_on_recorded_frames(act_exported):
    _, _, out, report, frames = act_exported
    assert json.loads(out.with_suffix(".parity.json").read_text()) == json.loads(json.dumps(report))
    assert report["observations"] == frames
    assert report["max_abs_diff_actions_deg"] <= 1e-4 and report["fp32_parity_ok"]
    assert len(report["max_abs_diff_actions_deg_per_joint"]) == 5
    lo, hi = report["actions_range_deg"]
    assert hi - lo > 1.0  # the policy's output really varies over the frames (parity is not of a constant)
    assert report["latency_fp32_1thread"]["p50_ms"] > 0


def test_the_backbones_batch_norm_is_folded_into_its_convolutions(act_exported):
    # what the server runs has no per-channel arithmetic between convolutions (it costs the seed-size
    # model ~40 % of its CPU inference); the parity above is of this folded file
    _, _, out, report, _ = act_exported
    graph = onnx.load(str(out)).graph
    assert report["graph_passes"]["folded_conv_affine_chains"] >= 1 and report["graph_passes"]["folded_pad_maxpool"] == 1
    producer = {o: n for n in graph.node for o in n.output}
    after_conv = [n.op_type for n in graph.node if n.op_type in ("Sub", "Mul", "Add", "Div")
                  and n.input[0] in producer and producer[n.input[0]].op_type == "Conv"
                  and all(i in {t.name for t in graph.initializer} for i in n.input[1:])]
    assert after_conv == [] and "Pad" not in {n.op_type for n in graph.node}


def test_metadata_and_the_contract_the_server_checks(act_exported):
    from mjxlab_deploy.arm.policy_runner import ArmPolicy

    _, cfg, out, _, _ = act_exported
    model = onnx.load(str(out))
    meta = {p.key: p.value for p in model.metadata_props}
    assert set(ARM_META_KEYS) <= set(meta), sorted(set(ARM_META_KEYS) - set(meta))
    assert meta["contract"] == "arm-act-v1" and meta["normalization"] == "none"
    assert json.loads(meta["joint_names"]) == ["base_yaw", "shoulder", "elbow", "wrist_pitch", "gripper"]
    assert float(meta["control_hz"]) == cfg.env.control_hz
    assert json.loads(meta["joint_normalization_in_graph"])["action_mean"] == ACTION_MEAN_DEG
    assert [i.name for i in model.graph.input] == ["image", "state"] and [o.name for o in model.graph.output] == ["actions"]
    policy = ArmPolicy(str(out), threads=1)
    s = policy.spec
    assert (s.chunk_size, s.image_height, s.image_width) == (CHUNK, HEIGHT, WIDTH)
    assert s.home_deg == tuple(HOME) and s.limits.tolist() == [[0.0, 180.0]] * 5
    batch = policy.session.run(["actions"], {"image": np.random.default_rng(0).random((3, 3, HEIGHT, WIDTH), dtype=np.float32),
                                             "state": np.full((3, 5), 90.0, np.float32)})[0]
    assert batch.shape == (3, CHUNK, 5) and np.all(np.isfinite(batch))


def test_the_cli_finds_the_act_exporter_and_bad_requests_are_named(act_exported):
    from mjxlab import registry
    from mjxlab.bc.act import ACT
    from mjxlab.export import act as act_export

    from mjxlab import jobs
    from mjxlab.config import ConfigError

    run, cfg, out, _, _ = act_exported
    assert registry.exporter(cfg.task) is act_export
    with pytest.raises(ConfigError, match="act_arm export takes no --quantize; it takes --out, --opset, --checkpoint"):
        jobs.build_request(act_export.ExportRequest, ["--out", "q.onnx", "--quantize", "int8"], "act_arm export")
    with pytest.raises(ConfigError, match=r"--checkpoint 3: no such checkpoint .* kept: 0"):
        act_export.export(run, act_export.ExportRequest(out=str(out.with_name("c.onnx")), checkpoint="3"))
    with pytest.raises(ValueError, match=r"parity images must be \[N, 3, 48, 64\]"):
        act_export.export_policy(cfg, ACT(cfg.model), {}, None, out.with_name("x.onnx"), np.zeros((2, 48, 64, 3), np.float32),
                                 np.zeros((2, 5), np.float32))


# ----- the loop, closed on loopback -------------------------------------------------------------
class RecordingBrain:
    """The client's `RemoteBrain`, keeping each observation sent and each reply received."""

    def __init__(self, brain):
        self.brain, self.observations, self.replies = brain, [], []

    def request(self, obs, timeout):
        result = self.brain.request(obs, timeout)
        self.observations.append(obs)
        self.replies.append(result.reply)
        return result

    def close(self):
        self.brain.close()


class WatchedArm:
    """The sim arm, recording what the physics held and where the joints were around each step."""

    def __init__(self, arm):
        self.arm, self.held, self.before, self.after = arm, [], [], []

    def set_joints(self, deg):
        self.before.append(self.arm.true_joint_deg())
        self.arm.set_joints(deg)

    def step(self, dt):
        self.arm.step(dt)
        self.held.append(self.arm.sim_command_deg())
        self.after.append(self.arm.true_joint_deg())

    def capture_jpeg(self):
        return self.arm.capture_jpeg()

    def joint_state(self):
        return self.arm.joint_state()


def test_closed_loop_on_loopback_with_the_mjx_sim_hal(act_exported, sim_arm, tmp_path):
    from mjxlab_deploy.arm.client import ClientConfig, RemoteBrain, run_loop
    from mjxlab_deploy.arm.policy_runner import ArmPolicy
    from mjxlab_deploy.arm.server import ArmServer, ServerConfig
    from mjxlab_deploy.arm.telemetry import TelemetryWriter, read_rows
    from mjxlab.tasks.arm.sim_hal import MJXArmHAL

    _, _, out, _, _ = act_exported
    assert isinstance(sim_arm, MJXArmHAL)
    frames = 5
    sim_arm.reset(seed=0)
    sim_arm.commands.clear()
    arm = WatchedArm(sim_arm)
    server = ArmServer(ArmPolicy(str(out), threads=1), ServerConfig(host="127.0.0.1", port=0))
    brain = RecordingBrain(RemoteBrain(*server.start()))
    cfg = ClientConfig(rate_hz=sim_arm.rate_hz, frames=frames, reply_timeout_s=3.0, home_timeout_s=10.0)
    try:
        with TelemetryWriter(tmp_path / "loop.csv") as telemetry:
            result = run_loop(arm, brain, cfg, telemetry)
    finally:
        server.stop()

    assert result.reason == "frames" and result.statuses == {"ok": frames}
    assert server.stats["frames"] == frames
    actions = np.array([r.action for r in brain.replies])
    assert all(r.ok and len(r.chunk) == CHUNK for r in brain.replies)
    commands = np.array(sim_arm.commands)
    # every reply became the servo command, the physics held exactly it, and the arm went home at the end
    np.testing.assert_array_equal(commands[:frames], actions)
    np.testing.assert_allclose(np.array(arm.held), actions, atol=1e-4)
    np.testing.assert_array_equal(commands[-1], HOME)
    # open loop, as on the real arm: each observation's state is the previous command
    states = np.array([o.state for o in brain.observations])
    np.testing.assert_array_equal(states[0], HOME)
    np.testing.assert_array_equal(states[1:], actions[:-1])
    # the policy moved the arm away from home, and the servos moved the joints towards their targets
    assert np.abs(actions - HOME).max() > 5.0
    before, after = np.array(arm.before[:frames]), np.array(arm.after)
    far = np.abs(actions - before) > 6.0  # beyond deadband + horn offset
    assert far.any()
    assert np.all(np.abs(actions - after)[far] < np.abs(actions - before)[far])

    rows = read_rows(tmp_path / "loop.csv")
    assert [r["status"] for r in rows] == ["ok"] * frames
    np.testing.assert_allclose([[float(r[f"cmd_{i}"]) for i in range(5)] for r in rows], actions, atol=1e-3)
    for stage in ("capture_ms", "encode_ms", "send_ms", "inference_ms", "reply_ms", "actuation_ms", "total_ms"):
        assert all(r[stage] != "" for r in rows), stage
    assert all(float(r["inference_ms"]) > 0 and float(r["total_ms"]) > 0 for r in rows)


def test_sim_hal_options_are_checked():
    from mjxlab.tasks.arm.sim_hal import make

    with pytest.raises(ValueError, match="height must be an integer"):
        make(height="48")
    with pytest.raises(ValueError, match="at least 8x8"):
        make(height=4, width=64)

"""The shared ONNX policy runner: contract checks, metadata, preprocessing, actions."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto

import _lane_onnx as lane
from mjxlab_deploy.contract import ContractError
from mjxlab_deploy.lane_policy import EVAL, TRAIN, LanePolicy, gray_to_obs, steering_command
from mjxlab_deploy.onnx_header import read_model_header
from mjxlab_deploy.onnx_model import MetadataWarning


@pytest.fixture
def model_path(tmp_path):
    return lane.lane_model(tmp_path / "lane.onnx")


@pytest.fixture
def policy(model_path):
    return LanePolicy(model_path, seed=0)


def frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """Random camera frames plus the extremes (all black saturates left, all white right)."""
    rng = np.random.default_rng(seed)
    out = [rng.integers(0, 256, (120, 160), dtype=np.uint8) for _ in range(n)]
    return out + [np.zeros((120, 160), np.uint8), np.full((120, 160), 255, np.uint8)]


# ----- contract ------------------------------------------------------------------------------
BROKEN = {
    "renamed output": (dict(output_names=("mu", "std_u", "value")), ["output 'mu_u' missing", "'mu'"]),
    "renamed input": (dict(obs_name="image"), ["input 'obs' missing", "'image'"]),
    "wrong input shape": (dict(obs_shape=("N", 1, 96, 96)), ["input 'obs'", "[N,1,96,96]", "[N,1,120,160]"]),
    "wrong input rank": (dict(obs_shape=("N", 120, 160)), ["input 'obs'", "rank 3"]),
    "fixed batch": (dict(obs_shape=(1, 1, 120, 160)), ["input 'obs'", "dynamic batch"]),
    "wrong output shape": (dict(mu_width=2), ["output 'mu_u'", "[N,2]", "[N,1]"]),
    "float64": (dict(dtype=TensorProto.DOUBLE), ["input 'obs'", "float64", "float32"]),
    "opset too new": (dict(opset=30, ir_version=10), ["opset 30", "onnxruntime", "supports up to opset"]),
    "IR too new": (dict(ir_version=99), ["IR version 99", "onnxruntime"]),
    "other contract": (dict(metadata=lane.meta_with(contract="arm-v1")), ["'arm-v1'", "lane-v1"]),
    "unknown preprocessing": (dict(metadata=lane.meta_with(preprocessing="rgb_div255")), ["preprocessing", "rgb_div255"]),
    "non-numeric limit": (dict(metadata=lane.meta_with(steering_limit_deg="wide")), ["steering_limit_deg", "wide"]),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_contract_error_names_the_problem(tmp_path, case):
    kwargs, needles = BROKEN[case]
    path = lane.lane_model(tmp_path / "broken.onnx", **kwargs)
    with pytest.raises(ContractError) as err:
        LanePolicy(path)
    for needle in needles:
        assert needle in str(err.value), f"{case}: {needle!r} not in {err.value}"


def test_not_an_onnx_file_is_a_contract_error(tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a model")
    with pytest.raises(ContractError, match="junk.onnx"):
        LanePolicy(junk)
    with pytest.raises(ContractError, match="no such model"):
        LanePolicy(tmp_path / "missing.onnx")


def test_header_reader_agrees_with_onnx(model_path):
    """The dependency-free protobuf reader sees what ``onnx.load`` sees."""
    header = read_model_header(model_path)
    ref = onnx.load(str(model_path))
    assert header.ir_version == ref.ir_version
    assert header.opsets == {"ai.onnx": ref.opset_import[0].version} == {"ai.onnx": 17}
    assert [(i.name, i.dtype, i.shape) for i in header.inputs] == [("obs", "float32", ("N", 1, 120, 160))]
    assert [o.name for o in header.outputs] == ["mu_u", "std_u", "value"]


# ----- metadata ------------------------------------------------------------------------------
def test_metadata_is_read(tmp_path):
    meta = lane.meta_with(steering_limit_deg="60", forward_speed_mm_s="120.5", control_period_ms="50")
    policy = LanePolicy(lane.lane_model(tmp_path / "m.onnx", metadata=meta))
    m = policy.meta
    assert (m.steering_limit_deg, m.forward_speed_mm_s, m.control_period_ms) == (60.0, 120.5, 50.0)
    assert (m.config_hash, m.commit, m.contract) == ("cafe1234", "0123abc", "lane-v1")
    assert m.missing == () and policy.steering_limit_deg == 60.0


def test_missing_metadata_falls_back_to_seed_defaults_with_warning(tmp_path):
    path = lane.lane_model(tmp_path / "bare.onnx", metadata=None)
    with pytest.warns(MetadataWarning, match="steering_limit_deg"):
        policy = LanePolicy(path)
    m = policy.meta
    assert (m.steering_limit_deg, m.forward_speed_mm_s, m.control_period_ms) == (90.0, 150.0, 100.0)
    assert m.obs_norm is None and m.commit is None


# ----- preprocessing -------------------------------------------------------------------------
def test_preprocess_is_exactly_u8_div_255(policy):
    frame = (np.arange(120 * 160) % 256).astype(np.uint8).reshape(120, 160)  # every byte value
    expected = (frame.astype(np.float32) / np.float32(255.0))[None, None]
    for given in (frame, frame.tobytes(), bytearray(frame.tobytes()), memoryview(frame.tobytes())):
        obs = policy.preprocess(given)
        assert obs.dtype == np.float32 and obs.shape == (1, 1, 120, 160)
        assert np.array_equal(obs, expected)  # bit-exact, not approximately
    assert obs.reshape(-1)[255] == np.float32(1.0) and obs.reshape(-1)[0] == 0.0


def test_preprocess_rejects_wrong_frames(policy):
    with pytest.raises(ValueError, match="19200"):
        policy.preprocess(bytes(100))
    with pytest.raises(ValueError, match="uint8"):
        policy.preprocess(np.zeros((120, 160), np.float32))


def test_preprocess_applies_metadata_normalisation(tmp_path):
    meta = lane.meta_with(obs_normalization={"mean": 0.5, "std": 0.25})
    policy = LanePolicy(lane.lane_model(tmp_path / "n.onnx", metadata=meta))
    frame = frames(1)[0]
    x = frame.astype(np.float32) / np.float32(255.0)
    assert np.array_equal(policy.preprocess(frame)[0, 0], (x - np.float32(0.5)) / np.float32(0.25))
    with pytest.raises(ContractError, match="obs_normalization"):
        LanePolicy(lane.lane_model(tmp_path / "b.onnx", metadata=lane.meta_with(obs_normalization={"mean": 0})))


# ----- actions -------------------------------------------------------------------------------
@pytest.mark.parametrize("limit", [None, 45.0])
def test_eval_action_is_int_clip_limit_tanh_mu(model_path, limit):
    policy = LanePolicy(model_path, steering_limit_deg=limit)
    lim = limit or 90.0
    for frame in frames(8):
        a = policy.act(policy.preprocess(frame), EVAL)
        assert a.u == a.mu
        assert a.steer_cmd == int(np.clip(lim * np.tanh(a.mu), -lim, lim))
        assert a.mu == pytest.approx(lane.expected_mu(frame), abs=1e-5)  # the model really ran
        assert a.std == pytest.approx(lane.STD) and isinstance(a.steer_cmd, int)
    assert policy.act(policy.preprocess(frames(0)[0]), EVAL).steer_cmd == -int(lim * np.tanh(2.0))


def test_steering_command_truncates_and_saturates():
    assert steering_command(0.0, 90.0)[0] == 0
    assert steering_command(50.0, 90.0)[0] == 90 and steering_command(-50.0, 90.0)[0] == -90
    assert steering_command(0.5, 90.0) == (int(90 * np.tanh(0.5)), pytest.approx(90 * np.tanh(0.5)))
    assert steering_command(-0.5, 90.0)[0] == -41  # toward zero, as int() does


def test_train_mode_is_stochastic_and_seedable(model_path):
    obs = gray_to_obs(frames(1)[0])
    a, b = LanePolicy(model_path, seed=7), LanePolicy(model_path, seed=7)
    seq_a = [a.act(obs, TRAIN).u for _ in range(200)]
    seq_b = [b.act(obs, TRAIN).u for _ in range(200)]
    seq_c = [LanePolicy(model_path, seed=8).act(obs, TRAIN).u for _ in range(3)]
    assert seq_a == seq_b and seq_a[:3] != seq_c
    mu = a.act(obs, EVAL).mu
    eps = (np.array(seq_a) - mu) / lane.STD
    assert abs(eps.mean()) < 0.25 and 0.75 < eps.std() < 1.25  # u = mu + std * N(0, 1)
    for act in (a.act(obs, TRAIN) for _ in range(20)):
        assert act.steer_cmd == int(np.clip(90 * np.tanh(act.u), -90, 90))
    with pytest.raises(ValueError, match="mode"):
        a.act(obs, "explore")


def test_batch_inference_has_dynamic_n(policy):
    obs = np.concatenate([gray_to_obs(f) for f in frames(3)])
    mu, std, value = policy.infer(obs)
    assert mu.shape == std.shape == value.shape == (5, 1)
    with pytest.raises(ValueError, match=r"\[1,1,120,160\]"):
        policy.act(obs, EVAL)

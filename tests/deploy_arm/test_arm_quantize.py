"""The int8 arm policy: batch norm folded into the convolutions without changing the graph's
numbers, the arm contract kept, and a parity report on frames the calibration never saw."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from arm_testlib import make_tiny_act, make_tiny_conv_act, write_episodes

from mjxlab_deploy.arm import graph_passes, quantize
from mjxlab_deploy.arm.policy_runner import ArmPolicy


def _run(model, image, state):
    sess = ort.InferenceSession(model.SerializeToString() if hasattr(model, "SerializeToString") else str(model),
                                providers=["CPUExecutionProvider"])
    return sess.run(["actions"], {"image": image, "state": state})[0]


def test_batch_norm_chains_fold_into_the_convolutions_exactly(tmp_path):
    path = make_tiny_conv_act(tmp_path / "conv.onnx")
    model = onnx.load(str(path))
    assert graph_passes.fold_conv_affine(model) == 2
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("Sub") == 0 and ops.count("Mul") == 0 and ops.count("Conv") == 2
    rng = np.random.default_rng(0)
    image = rng.random((2, 3, 24, 32), dtype=np.float32)
    state = rng.uniform(60, 120, (2, 5)).astype(np.float32)
    np.testing.assert_allclose(_run(model, image, state), _run(path, image, state), atol=1e-4)


def test_the_stems_minus_inf_pad_folds_into_its_max_pool_exactly(tmp_path):
    path = make_tiny_conv_act(tmp_path / "conv.onnx")
    model = onnx.load(str(path))
    assert graph_passes.fold_pad_into_maxpool(model) == 1
    assert "Pad" not in [n.op_type for n in model.graph.node]
    rng = np.random.default_rng(2)
    image = rng.random((2, 3, 24, 32), dtype=np.float32)
    state = rng.uniform(60, 120, (2, 5)).astype(np.float32)
    np.testing.assert_array_equal(_run(model, image, state), _run(path, image, state))


def test_a_chain_stops_where_its_result_has_another_reader(tmp_path):
    path = tmp_path / "conv.onnx"
    model = onnx.load(str(make_tiny_conv_act(path)))
    # a second reader of the first Sub's output: the fold may take the Sub, not what follows it
    model.graph.node.append(onnx.helper.make_node("Identity", ["sub_1"], ["sub_1_copy"]))
    model.graph.output.append(onnx.helper.make_tensor_value_info("sub_1_copy", onnx.TensorProto.FLOAT, ["N", 8, 12, 16]))
    onnx.save(model, str(path))
    assert graph_passes.fold_conv_affine(model) == 2
    assert [n.op_type for n in model.graph.node].count("Mul") == 2  # the first chain's two Muls stay
    rng = np.random.default_rng(1)
    feeds = {"image": rng.random((1, 3, 24, 32), dtype=np.float32), "state": np.full((1, 5), 90.0, np.float32)}
    folded = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feeds)
    original = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)
    for a, b in zip(folded, original):  # the actions and the Sub's output, both unchanged
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_calibration_and_parity_frames_are_disjoint():
    calib, held_out = quantize.split_calibration(50, 32)
    assert len(calib) == 32 and len(held_out) == 18 and not set(calib) & set(held_out)
    with pytest.raises(ValueError, match="at least 2"):
        quantize.split_calibration(1, 1)


def test_int8_model_keeps_the_contract_and_reports_parity(tmp_path):
    fp32 = make_tiny_conv_act(tmp_path / "act.onnx")
    episodes = write_episodes(tmp_path / "episodes", episodes=2, frames=12)
    report = quantize.quantize(fp32, episodes, tmp_path / "act.int8.onnx", calibration_frames=16)
    int8 = ArmPolicy(str(tmp_path / "act.int8.onnx"), threads=1)  # the server's contract check
    assert int8.spec == ArmPolicy(str(fp32), threads=1).spec  # metadata carried over
    props = int8.session.get_modelmeta().custom_metadata_map
    how = json.loads(props["quantization"])
    assert how["calibration_frames"] == 16 and how["folded_conv_affine_chains"] == 2 and how["folded_pad_maxpool"] == 1
    ops = {n.op_type for n in onnx.load(str(tmp_path / "act.int8.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    on_disk = json.loads((tmp_path / "act.int8.parity.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    assert report["frames"] == 24 - 16  # held out of the calibration
    assert 0.0 < report["max_abs_diff_deg"] < 2.5  # int8, so not exact; well inside the SG90's deadband


def test_quantize_names_what_is_missing(tmp_path):
    fp32 = make_tiny_act(tmp_path / "act.onnx")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no finished episodes"):
        quantize.quantize(fp32, tmp_path / "empty", tmp_path / "out.onnx")
    assert quantize.main([str(fp32), str(tmp_path / "empty"), "--out", str(tmp_path / "out.onnx")]) == 2


def test_an_old_export_is_folded_from_the_command_line_to_the_same_actions(tmp_path, capsys):
    old = make_tiny_conv_act(tmp_path / "old.onnx")
    assert graph_passes.main([str(old), "--out", str(tmp_path / "new.onnx")]) == 0
    assert "2 conv chains and 1 pools folded" in capsys.readouterr().out
    new = ArmPolicy(str(tmp_path / "new.onnx"), threads=1)  # still the arm contract, metadata kept
    assert new.spec == ArmPolicy(str(old), threads=1).spec
    ops = [n.op_type for n in onnx.load(str(tmp_path / "new.onnx")).graph.node]
    assert "Pad" not in ops and "Sub" not in ops
    rng = np.random.default_rng(3)
    image = rng.random((2, 3, 24, 32), dtype=np.float32)
    state = rng.uniform(60, 120, (2, 5)).astype(np.float32)
    np.testing.assert_allclose(_run(tmp_path / "new.onnx", image, state), _run(old, image, state), atol=1e-4)
    with pytest.raises(SystemExit):
        graph_passes.main([str(tmp_path / "missing.onnx"), "--out", str(tmp_path / "x.onnx")])

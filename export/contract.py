"""Checks an exported model must pass before `mjxlab export` keeps it.

In this order, each failure a `ContractError` that names what broke: the graph's signature
against the lane-v1 contract (names, dtypes, shapes, dynamic batch; the very `check_signature`
the robot runs), the requested opset, whether the installed onnxruntime can run that opset,
and `onnx.checker`. After the file is written, `mjxlab.export.lane` loads it with
`mjxlab_deploy.lane_policy.LanePolicy`, exactly as the robot will (session, probe run, metadata).
Also what every exported model carries whatever its contract: metadata props and the commit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import helper

from mjxlab.run import provenance
from mjxlab_deploy.contract import Contract, ContractError, ModelHeader, TensorInfo, check_signature
from mjxlab_deploy.lane_policy import LANE_CONTRACT
from mjxlab_deploy.onnx_model import runtime_failure


def _dtype_name(elem_type: int) -> str:
    try:
        return np.dtype(helper.tensor_dtype_to_np_dtype(elem_type)).name
    except (KeyError, TypeError, ValueError):
        return f"elem_type {elem_type}"


def _tensor_info(value: onnx.ValueInfoProto) -> TensorInfo:
    tensor = value.type.tensor_type
    if not value.type.HasField("tensor_type"):
        return TensorInfo(value.name, "non-tensor", None)
    shape = None
    if tensor.HasField("shape"):
        shape = tuple(d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in tensor.shape.dim)
    return TensorInfo(value.name, _dtype_name(tensor.elem_type), shape)


def header_of(model: onnx.ModelProto) -> ModelHeader:
    """What `mjxlab_deploy.onnx_header.read_model_header` would read from the saved file."""
    opsets = {(o.domain or "ai.onnx"): o.version for o in model.opset_import}
    return ModelHeader(model.ir_version, opsets, tuple(map(_tensor_info, model.graph.input)),
                       tuple(map(_tensor_info, model.graph.output)))


def runtime_opset_problem(opset: int, ir_version: int) -> str | None:
    """None if this onnxruntime builds a session at `opset`, else the runtime's own explanation."""
    import onnxruntime as ort

    x = helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    probe = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "opset_probe", [x], [y]),
                              opset_imports=[helper.make_opsetid("", opset)])
    probe.ir_version = ir_version
    try:
        ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime's own exception types
        return runtime_failure(str(err), opset)
    return None


def check_model(model: onnx.ModelProto, opset: int, contract: Contract = LANE_CONTRACT) -> None:
    """Contract signature, requested opset, runtime opset support, then onnx.checker."""
    problems = check_signature(header_of(model), contract)
    if problems:
        raise ContractError(f"exported model breaks the '{contract.name}' contract: {'; '.join(problems)}")
    got = {(o.domain or "ai.onnx"): o.version for o in model.opset_import}.get("ai.onnx")
    if got != opset:
        raise ContractError(f"exported model has ai.onnx opset {got}, {opset} was requested")
    problem = runtime_opset_problem(got, model.ir_version)
    if problem:
        raise ContractError(f"exported model: {problem}")
    try:
        onnx.checker.check_model(model, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as err:
        raise ContractError(f"exported model fails onnx.checker: {str(err).splitlines()[0]}") from None


def ir_to_proto(model) -> onnx.ModelProto:
    """An `onnx_ir.Model` from jax2onnx (`return_mode="ir"`) as a ModelProto, every value typed.

    jax2onnx builds the target shape of a reshape that keeps the dynamic batch dimension from
    Unsqueeze/Concat helpers whose outputs it leaves without a type (their shape is set), and
    onnx_ir then logs "The value type for shape [1] is not known" for each while serialising. Such
    a helper has the type of its inputs (int64 shape elements): giving it that type here removes
    the cause of the warning, and the serialised graph is otherwise the same.
    """
    import onnx_ir as ir

    for node in ir.traversal.RecursiveGraphIterator(model.graph):
        typed = [v.type for v in node.inputs if v is not None and v.type is not None]
        for value in node.outputs:
            if value.type is None and value.shape is not None and typed:
                value.type = typed[0]
    return ir.to_proto(model)


def source_commit() -> str:
    """HEAD of the repository the exporter runs from, `-dirty` if its tree has changes (MJXLAB_COMMIT if set)."""
    return provenance.commit(Path(__file__).parent, dirty=True)


def add_metadata(model: onnx.ModelProto, meta: dict[str, str]) -> onnx.ModelProto:
    """Replace the model's metadata props with `meta` (string keys and values)."""
    del model.metadata_props[:]
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    return model

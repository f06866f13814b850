"""Model contracts: what a runtime requires of an ONNX graph, checked against what a file declares.

A ``Contract`` names the inputs a runtime feeds and the outputs it reads (name, dtype, shape,
``None`` for the dynamic batch axis). A ``ModelHeader`` is what a model file declares (read by
``onnx_header.read_model_header`` on the robot, built from the ``onnx`` protos by the export).
``check_signature`` compares the two without running anything, so a wrong model is refused
even when onnxruntime could not load it. Robot-agnostic: each runtime defines its own contract
(``lane_policy.LANE_CONTRACT``; the arm's in ``export/act.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence


class ContractError(ValueError):
    """The model file cannot be driven safely by this runtime; the message says why."""


Dim = int | None  # None: dynamic (batch) axis


@dataclass(frozen=True)
class TensorSpec:
    """One named tensor of a contract; ``None`` dims must be dynamic in the model."""

    name: str
    dtype: str
    shape: tuple[Dim, ...]


@dataclass(frozen=True)
class Contract:
    """What a runtime needs of a model: its inputs, the outputs it reads, a name."""

    name: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


@dataclass(frozen=True)
class TensorInfo:
    """A graph input or output as declared in the file; ``shape`` None: rank unknown."""

    name: str
    dtype: str
    shape: tuple[int | str | None, ...] | None


@dataclass(frozen=True)
class ModelHeader:
    """What the file declares: IR version, opsets per domain, graph inputs and outputs."""

    ir_version: int
    opsets: dict[str, int]
    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]


def format_shape(shape: Sequence[Any]) -> str:
    """``(None, 1, 120, 160)`` -> ``[N,1,120,160]``, the way the messages write shapes."""
    return "[" + ",".join("N" if d is None else str(d) for d in shape) + "]"


def check_tensor(kind: str, spec: TensorSpec, info: TensorInfo) -> list[str]:
    """Problems of one declared model tensor against its spec (empty list: fine)."""
    problems = []
    if info.dtype != spec.dtype:
        problems.append(f"{kind} '{spec.name}' has dtype {info.dtype}, contract needs {spec.dtype}")
    if info.shape is None:
        return problems  # rank not declared: the probe run checks what comes out
    want, got = format_shape(spec.shape), format_shape(info.shape)
    if len(info.shape) != len(spec.shape):
        problems.append(f"{kind} '{spec.name}' has rank {len(info.shape)} {got}, contract needs {want}")
        return problems
    for axis, (d, s) in enumerate(zip(info.shape, spec.shape)):
        if s is None and isinstance(d, int):
            problems.append(
                f"{kind} '{spec.name}' axis {axis} is fixed to {d}, contract needs a dynamic "
                f"batch axis {want}"
            )
        elif s is not None and isinstance(d, int) and d != s:
            problems.append(f"{kind} '{spec.name}' has shape {got}, contract needs {want}")
            break
    return problems


def check_signature(header: ModelHeader, contract: Contract) -> list[str]:
    """Names, dtypes and declared shapes of the file's graph against the contract."""
    problems: list[str] = []
    for kind, specs, infos in (
        ("input", contract.inputs, header.inputs),
        ("output", contract.outputs, header.outputs),
    ):
        by_name = {i.name: i for i in infos}
        for spec in specs:
            if spec.name not in by_name:
                problems.append(f"{kind} '{spec.name}' missing (model {kind}s: {sorted(by_name)})")
            else:
                problems += check_tensor(kind, spec, by_name[spec.name])
    return problems

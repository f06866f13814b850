"""The generic ONNX runner shared by every robot: a session whose contract was checked at load time.

``OnnxModel`` loads a CPU session (few threads, sequential), checks it against a ``Contract``
(the declared signature first, from the file's header; then that every input can be fed, and
a probe run on a batch of ``PROBE_BATCH`` for what really comes out) and exposes the metadata
props. Each robot subclasses it with its preprocessing and action decoding
(``lane_policy.LanePolicy``). Everything that can be wrong with a model is found at load time,
before a motor moves, and reported as a ``ContractError`` that names what is wrong.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mjxlab_deploy.contract import Contract, ContractError, check_signature
from mjxlab_deploy.onnx_header import read_model_header

os.environ.setdefault("ORT_LOG_SEVERITY_LEVEL", "3")
import onnxruntime as ort  # noqa: E402

PROBE_BATCH = 2  # a batch > 1 proves the batch axis really is dynamic


class MetadataWarning(UserWarning):
    """The model lacks optional metadata and a documented default is used instead."""


# ----- session loading -----------------------------------------------------------------------
def session_options(threads: int = 1) -> ort.SessionOptions:
    """CPU options for a small robot computer: few threads, sequential, quiet."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return opts


def runtime_failure(text: str, declared: int | None) -> str:
    """onnxruntime's load-failure text as a sentence that says what to change."""
    m = re.search(r"support for domain ai\.onnx is till opset (\d+)", text)
    if m or re.search(r"Opset \d+ is under development", text):
        limit = f"up to opset {m.group(1)}" if m else "only released opsets"
        return (
            f"model declares ai.onnx opset {declared} but onnxruntime "
            f"{ort.__version__} supports {limit}; re-export with a lower opset (default 17)"
        )
    m = re.search(r"Unsupported model IR version: (\d+), max supported IR version: (\d+)", text)
    if m:
        return (
            f"model IR version {m.group(1)} is newer than onnxruntime "
            f"{ort.__version__} supports (max {m.group(2)}); re-export with an older onnx"
        )
    return f"onnxruntime {ort.__version__} cannot load the model (ai.onnx opset {declared}): {text.strip()[-400:]}"


def explain_load_error(path: str | Path, err: Exception) -> str:
    """Turn onnxruntime's load failure of a file into a sentence that says what to change."""
    try:
        declared = read_model_header(path).opsets.get("ai.onnx")
    except ContractError:
        declared = None
    return f"{path}: {runtime_failure(str(err), declared)}"


def load_session(path: str | Path, threads: int = 1) -> ort.InferenceSession:
    """CPU InferenceSession; any load failure becomes a ContractError that says why."""
    try:
        return ort.InferenceSession(
            str(path), sess_options=session_options(threads), providers=["CPUExecutionProvider"]
        )
    except Exception as err:  # onnxruntime raises its own Fail/InvalidGraph/... types
        raise ContractError(explain_load_error(path, err)) from err


# ----- checks on the loaded session ---------------------------------------------------------
def check_feedable(session: ort.InferenceSession, contract: Contract) -> list[str]:
    """Inputs beyond the contract's would need values the runtime does not have."""
    wanted = {s.name for s in contract.inputs}
    extra = sorted({i.name for i in session.get_inputs()} - wanted)
    if extra:
        return [f"model has inputs {extra} the runtime cannot feed (contract: {sorted(wanted)})"]
    return []


def probe_feeds(contract: Contract, batch: int = PROBE_BATCH) -> dict[str, np.ndarray]:
    """Zeros of the contract's input shapes with ``batch`` on every dynamic axis."""
    return {
        s.name: np.zeros(tuple(batch if d is None else d for d in s.shape), dtype=s.dtype)
        for s in contract.inputs
    }


def check_probe(session: ort.InferenceSession, contract: Contract, batch: int = PROBE_BATCH) -> list[str]:
    """Run the model once on zeros and check what really comes out (shape, dtype, finite)."""
    names = [s.name for s in contract.outputs]
    try:
        values = session.run(names, probe_feeds(contract, batch))
    except Exception as err:
        return [f"probe run on a batch of {batch} failed: {str(err).strip()[-300:]}"]
    problems = []
    for spec, v in zip(contract.outputs, values):
        want = tuple(batch if d is None else d for d in spec.shape)
        if v.dtype != np.dtype(spec.dtype):
            problems.append(f"output '{spec.name}' returned dtype {v.dtype}, contract needs {spec.dtype}")
        if v.shape != want:
            problems.append(
                f"output '{spec.name}' returned shape {list(v.shape)} for a batch of {batch}, "
                f"contract needs {list(want)}"
            )
        elif not np.all(np.isfinite(v)):
            problems.append(f"output '{spec.name}' is not finite on a zero observation")
    return problems


# ----- metadata props ------------------------------------------------------------------------
def parse_meta_value(text: str) -> Any:
    """Metadata props are strings holding JSON (numbers, objects) or bare words."""
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        return text.strip()


def meta_float(meta: Mapping[str, str], key: str, default: float, missing: list[str]) -> float:
    """A positive finite number from the metadata, the default (noted) if absent."""
    if key not in meta or str(meta[key]).strip() == "":
        missing.append(key)
        return float(default)
    value = parse_meta_value(meta[key])
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ContractError(f"metadata '{key}' = {meta[key]!r} is not a number") from None
    if not math.isfinite(number) or number <= 0:
        raise ContractError(f"metadata '{key}' = {meta[key]!r} must be a positive finite number")
    return number


def meta_str(meta: Mapping[str, str], key: str, default: str | None, missing: list[str]) -> str | None:
    """A string from the metadata (JSON-quoted or bare), the default (noted) if absent."""
    if key not in meta or str(meta[key]).strip() == "":
        missing.append(key)
        return default
    value = parse_meta_value(meta[key])
    return value if isinstance(value, str) else str(meta[key]).strip()


# ----- the generic model ---------------------------------------------------------------------
class OnnxModel:
    """An onnxruntime session whose contract was checked at load time.

    Subclasses (one per robot) add their preprocessing and action decoding; the session,
    signature and probe checks, opset and metadata access live here.
    """

    contract: Contract

    def __init__(self, path: str | Path, contract: Contract, threads: int = 1) -> None:
        self.path = Path(path)
        self.contract = contract
        if not self.path.is_file():
            raise ContractError(f"{self.path}: no such model file")
        self.header = read_model_header(self.path)
        self._raise_if(check_signature(self.header, contract))
        self.session = load_session(self.path, threads)
        self._raise_if(check_feedable(self.session, contract) or check_probe(self.session, contract))
        meta = self.session.get_modelmeta()
        self.metadata: dict[str, str] = dict(meta.custom_metadata_map)
        declared = self.metadata.get("contract")
        if declared is not None and parse_meta_value(declared) != contract.name:
            raise ContractError(
                f"{self.path}: metadata says contract {declared!r}, this runtime drives "
                f"{contract.name!r}"
            )

    def _raise_if(self, problems: list[str]) -> None:
        if problems:
            raise ContractError(f"{self.path}: breaks the '{self.contract.name}' contract: " + "; ".join(problems))

    @property
    def opset(self) -> int | None:
        """The ai.onnx opset the file declares."""
        return self.header.opsets.get("ai.onnx")

    def run(self, feeds: Mapping[str, np.ndarray], names: Sequence[str] | None = None) -> list[np.ndarray]:
        """Raw session run on the contract's outputs (or ``names``)."""
        names = list(names or [s.name for s in self.contract.outputs])
        return self.session.run(names, dict(feeds))

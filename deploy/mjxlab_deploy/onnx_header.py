"""Read an ONNX file's header (IR version, opsets, graph signature) without the onnx package.

ONNX files are protobuf; the few fields needed here (ir_version, opset_import, the graph's
input/output ValueInfos) are read directly, seeking over node and initializer bytes, so the
contract is checked even when onnxruntime cannot load the model at all.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from mjxlab_deploy.contract import ContractError, ModelHeader, TensorInfo

_ELEM_TYPES = {
    1: "float32", 2: "uint8", 3: "int8", 4: "uint16", 5: "int16", 6: "int32", 7: "int64",
    8: "string", 9: "bool", 10: "float16", 11: "float64", 12: "uint32", 13: "uint64",
    16: "bfloat16",
}  # fmt: skip


def _read_varint(f: BinaryIO) -> int | None:
    """One protobuf varint, or None at end of input."""
    shift, value = 0, 0
    while True:
        b = f.read(1)
        if not b:
            return None if shift == 0 else value
        value |= (b[0] & 0x7F) << shift
        if not b[0] & 0x80:
            return value
        shift += 7


def _fields(f: BinaryIO, end: int) -> Iterator[tuple[int, int, Any]]:
    """(field number, wire type, varint value or (offset, length)) up to ``end``."""
    while f.tell() < end:
        tag = _read_varint(f)
        if tag is None:
            return
        num, wire = tag >> 3, tag & 7
        if wire == 0:
            yield num, wire, _read_varint(f) or 0
        elif wire == 2:
            n = _read_varint(f) or 0
            at = f.tell()
            yield num, wire, (at, n)
            f.seek(at + n)
        elif wire in (1, 5):
            f.seek(8 if wire == 1 else 4, os.SEEK_CUR)
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")


def _message(f: BinaryIO, span: tuple[int, int]) -> io.BytesIO:
    """A small nested message read into memory."""
    f.seek(span[0])
    return io.BytesIO(f.read(span[1]))


def _parse_dim(buf: io.BytesIO) -> int | str | None:
    """TensorShapeProto.Dimension: dim_value (1) or dim_param (2), else unknown."""
    for num, wire, v in _fields(buf, len(buf.getbuffer())):
        if num == 1 and wire == 0:
            return v - (1 << 64) if v >= 1 << 63 else v
        if num == 2 and wire == 2:
            return _message(buf, v).read().decode("utf-8", "replace")
    return None


def _parse_value_info(buf: io.BytesIO) -> TensorInfo:
    """ValueInfoProto -> TensorInfo (name, TypeProto.tensor_type elem_type and shape)."""
    name, dtype, shape = "", "non-tensor", None
    for num, wire, v in _fields(buf, len(buf.getbuffer())):
        if num == 1 and wire == 2:
            name = _message(buf, v).read().decode("utf-8", "replace")
        elif num == 2 and wire == 2:
            type_proto = _message(buf, v)
            for tnum, twire, tv in _fields(type_proto, len(type_proto.getbuffer())):
                if tnum != 1 or twire != 2:
                    continue
                tensor = _message(type_proto, tv)
                for fnum, fwire, fv in _fields(tensor, len(tensor.getbuffer())):
                    if fnum == 1 and fwire == 0:
                        dtype = _ELEM_TYPES.get(fv, f"elem_type {fv}")
                    elif fnum == 2 and fwire == 2:
                        shp = _message(tensor, fv)
                        shape = tuple(
                            _parse_dim(_message(shp, dv))
                            for dnum, dwire, dv in _fields(shp, len(shp.getbuffer()))
                            if dnum == 1 and dwire == 2
                        )
    return TensorInfo(name, dtype, shape)


def _parse_opset_id(buf: io.BytesIO) -> tuple[str, int]:
    """OperatorSetIdProto: domain (1), version (2)."""
    domain, version = "", 0
    for num, wire, v in _fields(buf, len(buf.getbuffer())):
        if num == 1 and wire == 2:
            domain = _message(buf, v).read().decode("utf-8", "replace")
        elif num == 2 and wire == 0:
            version = v
    return ("ai.onnx" if domain in ("", "ai.onnx") else domain), version


def read_model_header(path: str | Path) -> ModelHeader:
    """IR version, opsets and graph signature of an ONNX file (ContractError if not one)."""
    ir_version, opsets, inputs, outputs = 0, {}, [], []
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            for num, wire, v in _fields(f, size):
                if num == 1 and wire == 0:
                    ir_version = v
                elif num == 8 and wire == 2:
                    domain, version = _parse_opset_id(_message(f, v))
                    opsets[domain] = version
                elif num == 7 and wire == 2:
                    f.seek(v[0])
                    for gnum, gwire, gv in _fields(f, v[0] + v[1]):
                        if gnum in (11, 12) and gwire == 2:
                            info = _parse_value_info(_message(f, gv))
                            (inputs if gnum == 11 else outputs).append(info)
    except (OSError, ValueError, IndexError) as err:
        raise ContractError(f"{path}: cannot read as an ONNX model: {err}") from None
    if not ir_version or not opsets:
        raise ContractError(f"{path}: not an ONNX model (no IR version or opset found)")
    return ModelHeader(ir_version, opsets, tuple(inputs), tuple(outputs))

"""Exact graph passes over an exported arm policy: the same numbers, less work for onnxruntime.

Offline, on the machine that exports (they need the ``onnx`` package; the server and the Pi do not):

1. onnxruntime's basic graph optimisations (constant folding, transpose removal), which are
   hardware independent, so the file runs anywhere;
2. every chain of per-channel constants (Sub / Mul / Div / Add) that follows a Conv is folded
   into the Conv's weights and bias. The exporter writes the backbone's frozen batch norm that
   way; between convolutions those element-wise ops cost onnxruntime its blocked-layout fusions;
3. the ResNet stem's ``Pad(-inf) -> MaxPool`` becomes one padded MaxPool.

`mjxlab export` runs them on every ACT it writes (`fold_exact`); `quantize` runs them before it
quantises the convolutions, where the folded weights quantise per output channel like any other.
"""

from __future__ import annotations

import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

AFFINE_OPS = ("Sub", "Mul", "Div", "Add")


def require_onnx(purpose: str = "the graph passes") -> Any:
    try:
        import onnx
    except ImportError as e:
        raise RuntimeError(f"{purpose} needs the onnx package (pip install onnx; the server does not): {e}") from None
    return onnx


# ----------------------------------------------------------------------------- graph passes


def basic_optimized(model_path: str | Path, out_path: str | Path) -> None:
    """onnxruntime's hardware-independent optimisations, written to ``out_path``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    opts.optimized_model_filepath = str(out_path)
    opts.log_severity_level = 3
    ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])


def _per_channel(value: np.ndarray, channels: int) -> np.ndarray | None:
    """A constant that broadcasts per output channel over NCHW, as ``[channels]``; else None."""
    if value.size == 1:
        return np.full(channels, float(value.reshape(-1)[0]))
    if value.size == channels and value.ndim >= 3 and value.shape[-3] == channels:
        return value.reshape(-1).astype(np.float64)
    return None


def _consumers(graph: Any) -> dict[str, list[Any]]:
    """Value name -> the nodes that read it."""
    consumers: dict[str, list[Any]] = defaultdict(list)
    for node in graph.node:
        for name in node.input:
            consumers[name].append(node)
    return consumers


def _drop_nodes(graph: Any, removed: set[int]) -> None:
    """Removes the nodes whose ``id`` is in ``removed``, keeping the order of the rest."""
    kept = [node for node in graph.node if id(node) not in removed]
    del graph.node[:]
    graph.node.extend(kept)


def fold_conv_affine(model: Any) -> int:
    """Fold each run of constant per-channel Sub / Mul / Div / Add after a Conv into the Conv's
    weights and bias, in place; returns how many convolutions absorbed one. Only chains whose
    intermediate results feed nothing else are folded, so the graph computes the same values."""
    onnx = require_onnx()
    from onnx import numpy_helper

    graph = model.graph
    constants = {init.name: init for init in graph.initializer}
    consumers, graph_outputs = _consumers(graph), {o.name for o in graph.output}
    removed: set[int] = set()
    folded = 0
    for conv in graph.node:
        if conv.op_type != "Conv" or conv.input[1] not in constants:
            continue
        weight = numpy_helper.to_array(constants[conv.input[1]]).astype(np.float64)
        channels = weight.shape[0]
        has_bias = len(conv.input) > 2 and conv.input[2] != ""
        if has_bias and conv.input[2] not in constants:
            continue
        bias = numpy_helper.to_array(constants[conv.input[2]]).astype(np.float64) if has_bias else np.zeros(channels)
        scale, shift = np.ones(channels), np.zeros(channels)  # conv(x) * scale + shift
        out, chain = conv.output[0], []
        while out not in graph_outputs and len(consumers[out]) == 1:
            node = consumers[out][0]
            if node.op_type not in AFFINE_OPS or node.input[0] != out or node.input[1] not in constants:
                break
            c = _per_channel(numpy_helper.to_array(constants[node.input[1]]), channels)
            if c is None:
                break
            if node.op_type == "Sub":
                shift = shift - c
            elif node.op_type == "Add":
                shift = shift + c
            elif node.op_type == "Mul":
                scale, shift = scale * c, shift * c
            else:
                scale, shift = scale / c, shift / c
            chain.append(node)
            out = node.output[0]
        if not chain:
            continue
        w_name, b_name = f"{conv.output[0]}_weight_folded", f"{conv.output[0]}_bias_folded"
        w = (weight * scale.reshape(-1, *([1] * (weight.ndim - 1)))).astype(np.float32)
        graph.initializer.extend([numpy_helper.from_array(w, w_name),
                                  numpy_helper.from_array((bias * scale + shift).astype(np.float32), b_name)])
        x = conv.input[0]
        del conv.input[:]
        conv.input.extend([x, w_name, b_name])
        conv.output[0] = out  # the conv now produces what the chain's last node did
        removed.update(id(node) for node in chain)
        folded += 1
    _drop_nodes(graph, removed)
    used = {name for node in graph.node for name in node.input}
    unused = [init for init in graph.initializer if init.name not in used]
    for init in unused:
        graph.initializer.remove(init)
    onnx.checker.check_model(model)
    return folded


def fold_pad_into_maxpool(model: Any) -> int:
    """Turn each ``Pad(-inf) -> MaxPool`` into one MaxPool with ``pads``, in place; returns how
    many. The exporter writes the ResNet stem's pooling that way; MaxPool's own padding never
    wins a max either, so the values are the same and a copy of the stem's output is saved."""
    onnx = require_onnx()
    from onnx import helper, numpy_helper

    graph = model.graph
    constants = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    consumers, graph_outputs = _consumers(graph), {o.name for o in graph.output}
    removed: set[int] = set()
    for pad in graph.node:
        if pad.op_type != "Pad" or len(pad.input) not in (2, 3) or pad.output[0] in graph_outputs:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in pad.attribute}
        pads = constants.get(pad.input[1])
        value = constants.get(pad.input[2]) if len(pad.input) == 3 else None
        users = consumers[pad.output[0]]
        if attrs.get("mode", b"constant") != b"constant" or pads is None or value is None or len(users) != 1:
            continue
        pool = users[0]
        pool_attrs = {a.name: helper.get_attribute_value(a) for a in pool.attribute}
        rank = len(pads) // 2
        if (pool.op_type != "MaxPool" or not np.isneginf(value).all() or np.any(pads < 0) or np.any(pads[[0, 1, rank, rank + 1]])
                or pool_attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", b"VALID") or any(pool_attrs.get("pads", []))):
            continue
        spatial = [int(v) for v in list(pads[2:rank]) + list(pads[rank + 2 :])]
        kept = [a for a in pool.attribute if a.name not in ("auto_pad", "pads")]
        del pool.attribute[:]
        pool.attribute.extend([*kept, helper.make_attribute("pads", spatial)])
        pool.input[0] = pad.input[0]
        removed.add(id(pad))
    _drop_nodes(graph, removed)
    onnx.checker.check_model(model)
    return len(removed)


def fold_exact(model: Any) -> tuple[Any, dict[str, int]]:
    """``model`` (an ``onnx.ModelProto``) through all three passes: the new model, its metadata
    kept, and how many chains and pools were folded."""
    onnx = require_onnx()
    with tempfile.TemporaryDirectory() as tmp:
        source, optimized = Path(tmp) / "source.onnx", Path(tmp) / "optimized.onnx"
        onnx.save(model, str(source))
        basic_optimized(source, optimized)
        folded = onnx.load(str(optimized))
    counts = {"folded_conv_affine_chains": fold_conv_affine(folded), "folded_pad_maxpool": fold_pad_into_maxpool(folded)}
    onnx.helper.set_model_props(folded, {p.key: p.value for p in model.metadata_props})
    return folded, counts


def main(argv: list[str] | None = None) -> int:
    """``python -m mjxlab_deploy.arm.graph_passes OLD.onnx --out NEW.onnx``: the passes on a file
    exported before `mjxlab export` ran them (a file that has had them comes out the same)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m mjxlab_deploy.arm.graph_passes", description=main.__doc__.splitlines()[0])
    p.add_argument("model", help="an exported arm policy (.onnx)")
    p.add_argument("--out", required=True, help="where the folded model goes")
    args = p.parse_args(argv)
    onnx = require_onnx()
    if not Path(args.model).is_file():
        p.error(f"{args.model}: no such file")
    folded, counts = fold_exact(onnx.load(args.model))
    onnx.save(folded, args.out)
    print(f"{args.out}: {counts['folded_conv_affine_chains']} conv chains and {counts['folded_pad_maxpool']} pools folded")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

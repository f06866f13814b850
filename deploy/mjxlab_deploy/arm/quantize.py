"""``python -m mjxlab_deploy.arm.quantize MODEL.onnx EPISODES/ --out MODEL.int8.onnx``: an int8
arm policy, and how far its actions stray from the fp32 one's.

Offline, on the machine that exports: it needs the ``onnx`` package, which the server and the
Pi do not. The steps:

1-2. the exact passes of ``graph_passes.fold_exact`` (onnxruntime's basic optimisations, the
   backbone's batch norm folded into the convolutions, the stem's pad folded into its pool),
   a no-op on a model `mjxlab export` wrote, which has had them; folded, the convolutions
   quantise per output channel like any other;
3. static QDQ quantisation of the convolutions: int8 weights per output channel, uint8
   activations calibrated on recorded frames (episodes in ``mjxlab_deploy.arm.episodes``
   format, decoded as the server decodes them). The transformer stays fp32;
4. parity on frames *not* used for calibration: fp32 vs int8 actions, in degrees, written to
   ``<out stem>.parity.json``. The output keeps the arm contract and its metadata (``ArmPolicy``
   loads it before it is kept) and says how it was made in a ``quantization`` prop.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from . import NUM_JOINTS
from .episodes import read_episode
from .graph_passes import fold_exact, require_onnx

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- data


def recorded_frames(episodes_root: str | Path) -> list[tuple[Any, int]]:
    """Every frame of every finished episode under ``episodes_root``, as (episode, index)."""
    root = Path(episodes_root)
    folders = sorted(p for p in root.glob("episode_*") if (p / "meta.json").exists())
    if not folders:
        raise ValueError(f"{root}: no finished episodes (episode_*/meta.json) to calibrate on")
    return [(episode, i) for episode in map(read_episode, folders) for i in range(len(episode.records))]


def decoded(frames: Sequence[tuple[Any, int]], policy: Any) -> tuple[np.ndarray, np.ndarray]:
    """Images ``[K, 3, H, W]`` decoded with ``policy.preprocess_jpeg`` (as the server decodes
    them) and states ``[K, 5]`` of the given frames."""
    images = np.stack([policy.preprocess_jpeg(episode.jpeg(i)) for episode, i in frames]).astype(np.float32)
    states = np.asarray([episode.records[i]["state"] for episode, i in frames], np.float32).reshape(-1, NUM_JOINTS)
    return images, states


def split_calibration(count: int, calibration: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint frame indices: ``calibration`` of them to calibrate on, the rest for parity."""
    if count < 2:
        raise ValueError(f"need at least 2 recorded frames (calibration and parity), got {count}")
    order = np.random.default_rng(seed).permutation(count)
    n = min(calibration, count - 1)
    return np.sort(order[:n]), np.sort(order[n:])


class _Frames:
    """onnxruntime's CalibrationDataReader, one frame at a time."""

    def __init__(self, images: np.ndarray, states: np.ndarray) -> None:
        self._items: Iterator[dict[str, np.ndarray]] = (
            {"image": images[i : i + 1], "state": states[i : i + 1]} for i in range(len(images))
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._items, None)


# ----------------------------------------------------------------------------- quantize + parity


def actions(model_path: str | Path, images: np.ndarray, states: np.ndarray) -> np.ndarray:
    from .policy_runner import ArmPolicy

    policy = ArmPolicy(str(model_path), threads=1)
    return np.stack([policy.predict(images[i], states[i]) for i in range(len(images))])


def parity(fp32: np.ndarray, int8: np.ndarray) -> dict[str, Any]:
    """How far the int8 chunks stray from the fp32 ones, in degrees."""
    diff = np.abs(fp32 - int8)
    first = diff[:, 0]  # the step the arm is commanded with first
    return {
        "frames": int(len(diff)),
        "max_abs_diff_deg": float(diff.max()),
        "p99_abs_diff_deg": float(np.percentile(diff, 99)),
        "mean_abs_diff_deg": float(diff.mean()),
        "max_abs_diff_deg_per_joint": diff.max(axis=(0, 1)).round(4).tolist(),
        "first_step_max_abs_diff_deg": float(first.max()),
        "first_step_p99_abs_diff_deg": float(np.percentile(first, 99)),
        "actions_range_deg": [float(fp32.min()), float(fp32.max())],
    }


def quantize(model_path: str | Path, episodes_root: str | Path, out_path: str | Path, calibration_frames: int = 64,
             max_parity_frames: int = 256, seed: int = 0) -> dict[str, Any]:
    """Write the int8 model to ``out_path`` and its parity report beside it; returns the report."""
    onnx = require_onnx("quantizing")
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    from .policy_runner import ArmPolicy

    model_path, out_path = Path(model_path), Path(out_path)
    fp32_policy = ArmPolicy(str(model_path), threads=1)
    frames = recorded_frames(episodes_root)
    calib, held_out = split_calibration(len(frames), calibration_frames, seed)
    held_out = held_out[np.linspace(0, len(held_out) - 1, min(max_parity_frames, len(held_out))).round().astype(int)]
    calib_images, calib_states = decoded([frames[i] for i in calib], fp32_policy)
    images, states = decoded([frames[i] for i in held_out], fp32_policy)  # parity, never calibrated on
    source = onnx.load(str(model_path))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        optimized = Path(tmp) / "optimized.onnx"
        model, folds = fold_exact(source)
        onnx.save(model, str(optimized))
        quantize_static(
            str(optimized), str(out_path), _Frames(calib_images, calib_states),
            quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv"], per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
        )
    quantized = onnx.load(str(out_path))
    how = {"scheme": "static QDQ: Conv weights int8 per output channel, activations uint8 (min-max); transformer fp32",
           **folds, "calibration_frames": int(len(calib)),
           "calibration_source": str(episodes_root), "fp32_model": model_path.name, "tool": "mjxlab_deploy.arm.quantize"}
    props = {p.key: p.value for p in source.metadata_props}
    props["quantization"] = json.dumps(how)
    onnx.helper.set_model_props(quantized, props)
    onnx.save(quantized, str(out_path))
    quantize_s = time.perf_counter() - t0
    try:
        ArmPolicy(str(out_path), threads=1)  # the server's own contract check
    except Exception:
        out_path.unlink(missing_ok=True)
        raise
    report = {
        "model": str(out_path),
        "fp32_model": str(model_path),
        "quantization": how,
        "model_bytes": out_path.stat().st_size,
        "fp32_model_bytes": model_path.stat().st_size,
        "quantize_seconds": round(quantize_s, 2),
        "parity_frames_held_out": True,
        **parity(actions(model_path, images, states), actions(out_path, images, states)),
    }
    out_path.with_suffix(".parity.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjxlab_deploy.arm.quantize", description=__doc__.splitlines()[0])
    p.add_argument("model", help="the fp32 arm policy (mjxlab export)")
    p.add_argument("episodes", help="folder of recorded episodes (episode_*/) to calibrate on and check against")
    p.add_argument("--out", required=True, help="where the int8 model goes (its .parity.json beside it)")
    p.add_argument("--calibration-frames", type=int, default=64)
    p.add_argument("--parity-frames", type=int, default=256, help="at most this many held-out frames for parity")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        report = quantize(args.model, args.episodes, args.out, args.calibration_frames, args.parity_frames)
    except (ValueError, RuntimeError) as e:
        log.error("%s", e)
        return 2
    print(json.dumps({k: v for k, v in report.items() if k != "quantization"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Load an ACT arm policy exported to ONNX and run it on one camera frame.

The contract (what ``mjxlab export`` writes for the arm):

* input ``image``: float32 ``[N, 3, H, W]``, RGB in [0, 1];
* input ``state``: float32 ``[N, 5]``, joint angles in degrees;
* output ``actions``: float32 ``[N, chunk, 5]``, joint targets in degrees (any
  normalisation lives inside the graph);
* metadata props: ``chunk_size``, ``image_height``, ``image_width`` (ints),
  ``joint_limits_deg`` (JSON ``[[lo, hi]] * 5``), ``control_hz`` (float, the rate the
  demonstrations were recorded at), optionally ``home_deg`` (JSON, 5 floats).

The model is checked against all of this at load time, so a wrong file fails before any
servo moves, with an error that names what is wrong. Self-contained on purpose (the generic
runner ``mjxlab_deploy.onnx_model`` was written beside it; they merge later).
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from . import NUM_JOINTS

REQUIRED_PROPS = ("chunk_size", "image_height", "image_width", "joint_limits_deg", "control_hz")
# A Pi camera v1 full frame; a JPEG claiming more pixels is refused before it is decoded.
MAX_IMAGE_PIXELS = 2592 * 1944


class PolicyLoadError(ValueError):
    """The ONNX file does not satisfy the arm policy contract."""


@dataclass(frozen=True)
class ArmModelSpec:
    chunk_size: int
    image_height: int
    image_width: int
    joint_limits_deg: tuple[tuple[float, float], ...]
    control_hz: float
    home_deg: tuple[float, ...] | None = None

    @property
    def limits(self) -> np.ndarray:
        return np.asarray(self.joint_limits_deg, dtype=np.float64)


@dataclass(frozen=True)
class TensorInfo:
    """Name, element type and shape of one graph input/output (dims: int, str or None)."""

    name: str
    type: str
    shape: tuple[Any, ...]


def _positive_int(props: Mapping[str, str], key: str) -> int:
    try:
        v = int(props[key])
    except ValueError:
        raise PolicyLoadError(f"metadata prop {key!r} must be an integer, got {props[key]!r}") from None
    if v <= 0:
        raise PolicyLoadError(f"metadata prop {key!r} must be positive, got {v}")
    return v


def _json_prop(props: Mapping[str, str], key: str) -> Any:
    try:
        return json.loads(props[key])
    except ValueError:
        raise PolicyLoadError(f"metadata prop {key!r} must be JSON, got {props[key]!r:.80}") from None


def parse_spec(props: Mapping[str, str]) -> ArmModelSpec:
    """Read the arm metadata props; every missing or malformed key is named."""
    missing = [k for k in REQUIRED_PROPS if k not in props]
    if missing:
        raise PolicyLoadError(
            f"ONNX metadata is missing {missing}; the arm contract needs {list(REQUIRED_PROPS)}"
        )
    limits = _json_prop(props, "joint_limits_deg")
    try:
        lim = np.asarray(limits, dtype=np.float64)
    except (TypeError, ValueError):
        lim = np.zeros(0)
    if lim.shape != (NUM_JOINTS, 2) or not np.all(np.isfinite(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
        raise PolicyLoadError(
            f"metadata prop 'joint_limits_deg' must be {NUM_JOINTS} [lo, hi] pairs with lo < hi, got {limits!r:.120}"
        )
    try:
        hz = float(props["control_hz"])
    except ValueError:
        hz = math.nan
    if not math.isfinite(hz) or hz <= 0:
        raise PolicyLoadError(f"metadata prop 'control_hz' must be a positive number, got {props['control_hz']!r}")
    home = None
    if "home_deg" in props:
        h = np.asarray(_json_prop(props, "home_deg"), dtype=np.float64)
        if h.shape != (NUM_JOINTS,) or not np.all(np.isfinite(h)):
            raise PolicyLoadError(f"metadata prop 'home_deg' must be {NUM_JOINTS} numbers, got {props['home_deg']!r}")
        home = tuple(float(v) for v in h)
    return ArmModelSpec(
        chunk_size=_positive_int(props, "chunk_size"),
        image_height=_positive_int(props, "image_height"),
        image_width=_positive_int(props, "image_width"),
        joint_limits_deg=tuple((float(a), float(b)) for a, b in lim),
        control_hz=hz,
        home_deg=home,
    )


def _check_tensor(
    infos: Sequence[TensorInfo], name: str, kind: str, expected: Sequence[int | str]
) -> None:
    """``expected`` holds ints for dims that must match and labels for free ones."""
    by_name = {t.name: t for t in infos}
    if name not in by_name:
        raise PolicyLoadError(f"model has no {kind} {name!r} ({kind}s: {sorted(by_name)})")
    t = by_name[name]
    label = "[" + ",".join(str(d) for d in expected) + "]"
    if t.type != "tensor(float)":
        raise PolicyLoadError(f"model {kind} {name!r} is {t.type}; expected float32 {label}")
    if len(t.shape) != len(expected):
        raise PolicyLoadError(f"model {kind} {name!r} has shape {list(t.shape)}; expected {label}")
    for got, want in zip(t.shape, expected):
        if isinstance(want, int) and isinstance(got, int) and got != want:
            raise PolicyLoadError(f"model {kind} {name!r} has shape {list(t.shape)}; expected {label}")


def validate_io(inputs: Sequence[TensorInfo], outputs: Sequence[TensorInfo], spec: ArmModelSpec) -> None:
    """The graph's inputs and outputs must match the contract and the metadata."""
    extra = sorted({t.name for t in inputs} - {"image", "state"})
    if extra:
        raise PolicyLoadError(f"model has unexpected inputs {extra}; the arm contract has only 'image' and 'state'")
    _check_tensor(inputs, "image", "input", ["N", 3, spec.image_height, spec.image_width])
    _check_tensor(inputs, "state", "input", ["N", NUM_JOINTS])
    _check_tensor(outputs, "actions", "output", ["N", spec.chunk_size, NUM_JOINTS])


def _pil_image() -> Any:
    try:
        from PIL import Image
    except ImportError as e:
        raise RuntimeError(f"decoding JPEG needs pillow (pip install 'mjxlab-deploy[jpeg]'): {e}") from None
    return Image


def decode_jpeg(
    jpeg: bytes, height: int, width: int, max_pixels: int = MAX_IMAGE_PIXELS, draft: bool = False
) -> np.ndarray:
    """JPEG -> float32 ``[3, H, W]`` RGB in [0, 1], bilinear-resized to the model's size.

    The pixel count is checked from the JPEG header before decoding, so a 1 KB file that
    claims 60000x60000 pixels costs nothing. ``draft`` lets libjpeg decode at a reduced
    scale first (much faster on a Pi, slightly different pixels from training)."""
    Image = _pil_image()
    with Image.open(io.BytesIO(jpeg)) as im:
        if im.format != "JPEG":
            raise ValueError(f"expected a JPEG, got {im.format}")
        w, h = im.size
        if w * h > max_pixels:
            raise ValueError(f"JPEG of {w}x{h} pixels exceeds the limit of {max_pixels}")
        if draft:
            im.draft("RGB", (width, height))
        rgb = im.convert("RGB")
    if rgb.size != (width, height):
        rgb = rgb.resize((width, height), Image.BILINEAR)
    # One float buffer, written once in [3, H, W] order: converting, scaling and transposing in
    # three steps allocated three, and in a server thread beside onnxruntime's int8 kernels those
    # fresh pages doubled the decode time (4 -> 8-12 ms at 480x640). Same values, bit for bit.
    out = np.empty((3, height, width), np.float32)
    np.multiply(np.asarray(rgb).transpose(2, 0, 1), np.float32(1.0 / 255.0), out=out)
    return out


class ArmPolicy:
    """An ACT ONNX model behind the arm contract, one frame at a time.

    ``session.run`` is thread-safe in onnxruntime, so one instance serves every client."""

    def __init__(
        self,
        path: str,
        threads: int | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        warmup: bool = True,
        draft_decode: bool = False,
    ) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
        # Idle intra-op threads spin by default, taking the cores that the client, the camera or
        # another job need: on 2 shared cores that made 2 threads slower than 1.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=list(providers))
        except Exception as e:  # onnxruntime raises its own exception types
            raise PolicyLoadError(f"onnxruntime cannot load {path}: {e}") from None
        self.path = str(path)
        self.spec = parse_spec(self.session.get_modelmeta().custom_metadata_map)
        info = lambda args: [TensorInfo(a.name, a.type, tuple(a.shape)) for a in args]  # noqa: E731
        validate_io(info(self.session.get_inputs()), info(self.session.get_outputs()), self.spec)
        self.draft_decode = draft_decode
        if warmup:  # first run allocates; keep it out of the first frame's latency
            s = self.spec
            self.predict(np.zeros((3, s.image_height, s.image_width), np.float32), np.zeros(NUM_JOINTS, np.float32))

    def preprocess_jpeg(self, jpeg: bytes) -> np.ndarray:
        return decode_jpeg(jpeg, self.spec.image_height, self.spec.image_width, draft=self.draft_decode)

    def predict(self, image: np.ndarray, state: Sequence[float]) -> np.ndarray:
        """One ``[3, H, W]`` image and 5 joint angles -> the ``[chunk, 5]`` action chunk."""
        feeds = {
            "image": np.asarray(image, dtype=np.float32)[None],
            "state": np.asarray(state, dtype=np.float32).reshape(1, NUM_JOINTS),
        }
        (actions,) = self.session.run(["actions"], feeds)
        chunk = np.asarray(actions[0], dtype=np.float64)
        if chunk.shape != (self.spec.chunk_size, NUM_JOINTS):
            raise ValueError(f"model returned actions of shape {actions.shape}; expected [1,{self.spec.chunk_size},5]")
        return chunk

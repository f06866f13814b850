"""The EyeBot lane policy: contract ``lane-v1`` on top of the generic ``OnnxModel``.

Gray camera frame in, steering command out: the training preprocessing (``u8 / 255`` then the
optional obs normalisation from the metadata) and ``act``, the squashed-Gaussian steering
command ``int(clip(limit * tanh(u), -limit, limit))``. Metadata a model lacks takes the seed's
values (``lanesim.world``) with a ``MetadataWarning``; anything else wrong is a
``ContractError`` at load time.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from mjxlab_deploy.contract import Contract, ContractError, TensorSpec, format_shape
from mjxlab_deploy.lanesim.camera import FRAME_HEIGHT, FRAME_WIDTH
from mjxlab_deploy.lanesim.world import CONTROL_PERIOD_MS, FORWARD_SPEED_MM_S, STEERING_LIMIT_DEG
from mjxlab_deploy.onnx_model import MetadataWarning, OnnxModel, meta_float, meta_str, parse_meta_value

# ----- the lane contract (ARCHITECTURE.md, seed 004) ------------------------------------
LANE_CONTRACT_NAME = "lane-v1"
OBS_NAME = "obs"
OUTPUT_NAMES = ("mu_u", "std_u", "value")
OBS_SHAPE = (1, 1, FRAME_HEIGHT, FRAME_WIDTH)  # one gray frame, NCHW
PREPROCESSING_GRAY_U8 = "gray_u8_div255_nchw"

EVAL, TRAIN = "eval", "train"
MODES = (EVAL, TRAIN)

LANE_CONTRACT = Contract(
    name=LANE_CONTRACT_NAME,
    inputs=(TensorSpec(OBS_NAME, "float32", (None, *OBS_SHAPE[1:])),),
    outputs=tuple(TensorSpec(n, "float32", (None, 1)) for n in OUTPUT_NAMES),
)


# ----- metadata ---------------------------------------------------------------------------------
def parse_obs_normalization(text: str | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``"none"`` or JSON ``{"mean": m, "std": s[, "eps": e]}`` -> float32 (mean, std + eps).

    ``m`` and ``s`` are scalars or arrays broadcastable to ``OBS_SHAPE`` ``[1,1,120,160]``; the
    training side normalised ``x = (u8/255 - mean) / (std + eps)``.
    """
    if text is None:
        return None
    value = parse_meta_value(text) if isinstance(text, str) else text
    if value is None or (isinstance(value, str) and value.lower() in ("none", "", "null")):
        return None
    if not isinstance(value, dict) or "mean" not in value or "std" not in value:
        raise ContractError(
            f"metadata 'obs_normalization' = {str(text)[:80]!r}: expected \"none\" or JSON "
            '{"mean": ..., "std": ...}'
        )
    try:
        mean = np.asarray(value["mean"], dtype=np.float32)
        std = np.asarray(value["std"], dtype=np.float32) + np.float32(value.get("eps", 0.0))
        np.broadcast_shapes(mean.shape, std.shape, OBS_SHAPE)
    except (TypeError, ValueError) as err:
        raise ContractError(f"metadata 'obs_normalization' does not fit {format_shape(OBS_SHAPE)}: {err}") from None
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        raise ContractError("metadata 'obs_normalization' needs finite mean and std > 0")
    return mean, std


@dataclass(frozen=True, eq=False)
class LaneMeta:
    """Deployment settings a lane model carries; ``missing`` names the defaulted keys."""

    steering_limit_deg: float
    forward_speed_mm_s: float
    control_period_ms: float
    preprocessing: str
    obs_norm: tuple[np.ndarray, np.ndarray] | None
    config_hash: str | None
    commit: str | None
    contract: str | None
    missing: tuple[str, ...] = field(default=())


def lane_meta(meta: Mapping[str, str]) -> LaneMeta:
    """Parse and validate the lane metadata props (missing ones take the seed's values)."""
    missing: list[str] = []
    limit = meta_float(meta, "steering_limit_deg", STEERING_LIMIT_DEG, missing)
    speed = meta_float(meta, "forward_speed_mm_s", FORWARD_SPEED_MM_S, missing)
    period = meta_float(meta, "control_period_ms", CONTROL_PERIOD_MS, missing)
    prep = meta_str(meta, "preprocessing", PREPROCESSING_GRAY_U8, missing) or PREPROCESSING_GRAY_U8
    if prep != PREPROCESSING_GRAY_U8:
        raise ContractError(
            f"metadata 'preprocessing' = {prep!r}: this runtime implements only "
            f"{PREPROCESSING_GRAY_U8!r}, so it cannot reproduce the training input"
        )
    norm_text = meta_str(meta, "obs_normalization", "none", missing)
    return LaneMeta(
        steering_limit_deg=limit,
        forward_speed_mm_s=speed,
        control_period_ms=period,
        preprocessing=prep,
        obs_norm=parse_obs_normalization(norm_text),
        config_hash=meta_str(meta, "config_hash", None, missing),
        commit=meta_str(meta, "commit", None, missing),
        contract=meta_str(meta, "contract", None, missing),
        missing=tuple(missing),
    )


# ----- preprocessing and the action ----------------------------------------------------------
def frame_to_u8(frame: Any, height: int = FRAME_HEIGHT, width: int = FRAME_WIDTH) -> np.ndarray:
    """A camera frame (bytes-like of H*W, ctypes buffer, or HxW[x1] uint8 array) as uint8 [H,W]."""
    if isinstance(frame, np.ndarray):
        arr = frame
        if arr.dtype != np.uint8:
            raise ValueError(f"gray frame must be uint8, got {arr.dtype}")
    else:
        try:
            arr = np.frombuffer(memoryview(frame).cast("B"), dtype=np.uint8)
        except TypeError:
            arr = np.asarray(frame)
            if arr.dtype != np.uint8:
                raise ValueError(f"gray frame must be uint8 bytes, got {arr.dtype}") from None
    if arr.size != height * width:
        raise ValueError(f"gray frame has {arr.size} pixels, expected {height}x{width}={height * width}")
    return arr.reshape(height, width)


def gray_to_obs(frame: Any, norm: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Training preprocessing: float32 ``u8 / 255`` as NCHW ``OBS_SHAPE``, then normalise."""
    x = frame_to_u8(frame).astype(np.float32) / np.float32(255.0)
    x = x[np.newaxis, np.newaxis]
    if norm is not None:
        mean, std = norm
        x = ((x - mean) / std).astype(np.float32, copy=False)
    return np.ascontiguousarray(x)


def steering_command(u: float, limit_deg: float) -> tuple[int, float]:
    """Seed 004 execution: (``int(clip(limit*tanh(u), -limit, limit))``, continuous angle)."""
    angle = float(limit_deg * np.tanh(u))
    return int(np.clip(angle, -limit_deg, limit_deg)), angle


def sample_u(mu: float, std: float, mode: str, rng: np.random.Generator) -> float:
    """Pre-tanh action: ``mu`` in eval, ``mu + std * eps`` in train (exploration as trained)."""
    if mode == EVAL:
        return float(mu)
    if mode == TRAIN:
        return float(mu + std * rng.standard_normal())
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


@dataclass(frozen=True)
class Action:
    """One decision: the integer steering command sent to VWSetSpeed and what produced it."""

    steer_cmd: int
    angle_deg: float
    u: float
    mu: float
    std: float
    value: float


class LanePolicy(OnnxModel):
    """The EyeBot lane-keeping policy: contract ``lane-v1``, gray camera in, steering out."""

    def __init__(
        self,
        path: str | Path,
        threads: int = 1,
        seed: int | None = None,
        steering_limit_deg: float | None = None,
    ) -> None:
        super().__init__(path, LANE_CONTRACT, threads)
        self.meta = lane_meta(self.metadata)
        if self.meta.missing:
            warnings.warn(
                f"{self.path.name}: metadata lacks {', '.join(self.meta.missing)}; using "
                f"limit={self.meta.steering_limit_deg:g} deg, speed={self.meta.forward_speed_mm_s:g} "
                f"mm/s, period={self.meta.control_period_ms:g} ms, "
                f"preprocessing={self.meta.preprocessing}, obs_normalization="
                f"{'none' if self.meta.obs_norm is None else 'set'}",
                MetadataWarning,
                stacklevel=2,
            )
        if steering_limit_deg is not None and not (0 < steering_limit_deg < math.inf):
            raise ValueError(f"steering_limit_deg must be positive, got {steering_limit_deg}")
        self.steering_limit_deg = float(steering_limit_deg or self.meta.steering_limit_deg)
        self.rng = np.random.default_rng(seed)

    def preprocess(self, frame: Any) -> np.ndarray:
        """Camera frame -> the exact float32 ``OBS_SHAPE`` tensor the policy was trained on."""
        return gray_to_obs(frame, self.meta.obs_norm)

    def infer(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mu_u, std_u, value), each [N,1], for a batch of preprocessed observations."""
        mu, std, value = self.run({OBS_NAME: obs})
        return mu, std, value

    def act(self, obs: np.ndarray, mode: str = EVAL) -> Action:
        """Steering command for one preprocessed observation of ``OBS_SHAPE``."""
        if obs.shape != OBS_SHAPE or obs.dtype != np.float32:
            raise ValueError(f"act needs float32 {format_shape(OBS_SHAPE)}, got {obs.dtype} {list(obs.shape)}")
        mu_a, std_a, value_a = self.infer(obs)
        mu, std, value = float(mu_a[0, 0]), float(std_a[0, 0]), float(value_a[0, 0])
        u = sample_u(mu, std, mode, self.rng)
        cmd, angle = steering_command(u, self.steering_limit_deg)
        return Action(steer_cmd=cmd, angle_deg=angle, u=u, mu=mu, std=std, value=value)

    def describe(self) -> str:
        """One line for the log: which model, which settings, where it came from."""
        m = self.meta
        return (
            f"{self.path.name} (opset {self.opset}, limit {self.steering_limit_deg:g} deg, "
            f"speed {m.forward_speed_mm_s:g} mm/s, period {m.control_period_ms:g} ms, "
            f"config {m.config_hash or '?'}, commit {m.commit or '?'})"
        )

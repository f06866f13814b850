"""Temporal ensembling of ACT action chunks, with the seed's gripper fix.

Every control step the policy predicts a chunk of the next ``chunk_size`` actions, so step ``t``
has been predicted by each of the last ``m = min(t + 1, chunk_size)`` chunks. ACT
(Zhao et al. 2023, ``imitate_episodes.py``) averages those predictions with weights

    w_i = exp(-k * i),   k = 0.01,

**where i = 0 is the OLDEST prediction** (the chunk made ``m - 1`` steps ago, read at index
``m - 1``) and ``i = m - 1`` is the chunk just predicted (read at index 0). With ``k > 0`` the
oldest prediction weighs most; with k = 0.01 the falloff is gentle and the result is a smoothing
filter. (Seed 001's prose says the freshest prediction gets weight 1.0; its formula and ACT's
code say the opposite. This module follows ACT and LeRobot: ``w_0`` is the oldest.)

The gripper is binary, and averaging it is what cost the seed 600-800 ms of closing lag
(older chunks still say "open" after the newest says "close"). So the gripper dimension is
never averaged: it is taken from the newest chunk, optionally through a hysteresis threshold
that snaps it to one of two positions and keeps it from chattering.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import GRIPPER_INDEX, NUM_JOINTS

LATEST = "latest"
HYSTERESIS = "hysteresis"


def ensemble_weights(m: int, k: float) -> np.ndarray:
    """Normalised ACT weights for ``m`` predictions ordered oldest first."""
    w = np.exp(-k * np.arange(m, dtype=np.float64))
    return w / w.sum()


def predictions_for_now(chunks_oldest_first: list[np.ndarray]) -> np.ndarray:
    """Each buffered chunk's prediction for the current step: the chunk made ``a`` steps ago
    is read at index ``a``. Returns ``[m, action_dim]``, oldest first."""
    m = len(chunks_oldest_first)
    return np.stack([c[m - 1 - pos] for pos, c in enumerate(chunks_oldest_first)])


@dataclass(frozen=True)
class GripperRule:
    """How the gripper action is chosen from the newest chunk.

    ``latest``: the newest chunk's value for now, unchanged. ``hysteresis``: snap to
    ``low_value`` once the raw value falls to ``low_threshold`` or below, to ``high_value``
    once it reaches ``high_threshold``, and otherwise keep the previous snapped value.
    """

    mode: str = LATEST
    low_threshold: float = 0.25
    high_threshold: float = 0.75
    low_value: float = 0.0
    high_value: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in (LATEST, HYSTERESIS):
            raise ValueError(f"gripper mode must be {LATEST!r} or {HYSTERESIS!r}, got {self.mode!r}")
        if self.mode == HYSTERESIS and not self.low_threshold < self.high_threshold:
            raise ValueError(
                f"gripper hysteresis needs low_threshold < high_threshold, got "
                f"{self.low_threshold} >= {self.high_threshold}"
            )

    @staticmethod
    def hysteresis_between(low_value: float, high_value: float, band: float = 0.25) -> "GripperRule":
        """Hysteresis between two gripper positions, switching ``band`` of the way in from
        the far end (band 0.25: close below 25 % of the travel, open above 75 %)."""
        lo, hi = sorted((float(low_value), float(high_value)))
        span = hi - lo
        return GripperRule(HYSTERESIS, lo + band * span, hi - band * span, lo, hi)


def apply_gripper(rule: GripperRule, raw: float, previous: float | None) -> float:
    """The gripper command for one step; ``previous`` is the last snapped value (or None)."""
    if rule.mode == LATEST:
        return float(raw)
    if raw <= rule.low_threshold:
        return rule.low_value
    if raw >= rule.high_threshold:
        return rule.high_value
    if previous is not None:
        return previous
    middle = 0.5 * (rule.low_threshold + rule.high_threshold)
    return rule.low_value if raw < middle else rule.high_value


class TemporalEnsembler:
    """One control session's chunk buffer. Call ``update`` once per control step with the new
    chunk; ``reset`` between episodes (or when a client reconnects) so old chunks never leak in.
    Memory is bounded: at most ``chunk_size`` chunks are kept."""

    def __init__(
        self,
        chunk_size: int,
        action_dim: int = NUM_JOINTS,
        k: float = 0.01,
        gripper_index: int | None = GRIPPER_INDEX,
        gripper: GripperRule = GripperRule(),
    ) -> None:
        if chunk_size < 1 or action_dim < 1:
            raise ValueError(f"chunk_size and action_dim must be >= 1, got {chunk_size}, {action_dim}")
        if gripper_index is not None and not 0 <= gripper_index < action_dim:
            raise ValueError(f"gripper_index {gripper_index} outside action_dim {action_dim}")
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.k = float(k)
        self.gripper_index = gripper_index
        self.gripper = gripper
        self._chunks: deque[np.ndarray] = deque(maxlen=chunk_size)
        self._gripper_state: float | None = None
        self.step = 0

    def reset(self) -> None:
        self._chunks.clear()
        self._gripper_state = None
        self.step = 0

    def update(self, chunk: np.ndarray) -> np.ndarray:
        """Add the chunk predicted at this step and return the action to execute now."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.shape != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"chunk must have shape {(self.chunk_size, self.action_dim)}, got {chunk.shape}"
            )
        self._chunks.append(chunk)
        preds = predictions_for_now(list(self._chunks))
        action = ensemble_weights(len(preds), self.k) @ preds
        if self.gripper_index is not None:
            g = self.gripper_index
            self._gripper_state = apply_gripper(self.gripper, float(chunk[0, g]), self._gripper_state)
            action[g] = self._gripper_state
        self.step += 1
        return action

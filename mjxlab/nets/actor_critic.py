"""Actor-critic networks for PPO over actions in [-1, 1]^A: pixel or vector observations.

`ActorCritic(obs) -> (mu, log_std, value)` with `mu`, `log_std` of shape [B, A] (pre-tanh) and
`value` of shape [B]. By `NetworkConfig`:

- `kind`: `pixel` is the seed-004 trunk (strided ReLU convs on NCHW frames in [0, 1], then an
  MLP); `mlp` is an MLP on flat vector observations.
- `shared_trunk`: one trunk feeds the mean and value heads (the seed's), or the policy and the
  value have trunks of their own (brax's layout; `value_hidden` sizes the value trunk).
- `log_std`: `global` (one parameter for every dimension, the seed's), `per_dim` (a parameter
  per dimension) or `state` (a head output, `softplus(x) + min_std` as brax's tanh-Normal).

The pixel trunk may average-pool first (`pool`) so that a quick CPU preset can run a smaller
internal resolution behind the same 120x160 contract.

`mirror` (pixel observations): the task is symmetric under a left-right flip of the image, with
action dimension i mapped to `mirror[i] * a_i` (-1: a signed turn, +1: e.g. a speed). The mean is
then built to respect it exactly: mu(x) = (m(x) + mirror * m(flip x)) / 2 (and the state std
head symmetric). A frame that looks the same mirrored, such as the bare floor inside an unmarked
crossing, then gets the neutral action (0 steering) by construction instead of whatever the
states that share its pixels taught the net. The value head is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjxlab.config import ConfigError

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": nn.tanh, "relu": nn.relu, "swish": nn.swish, "silu": nn.silu, "elu": nn.elu, "gelu": nn.gelu,
}
KINDS = ("pixel", "mlp")
LOG_STD_MODES = ("global", "per_dim", "state")
STATE_STD_MIN = 1e-3  # brax's NormalTanhDistribution floor


@dataclass(frozen=True)
class NetworkConfig:
    kind: str = "pixel"  # pixel (NCHW frames, the seed's conv trunk) | mlp (flat vector observations)
    conv_features: tuple[int, ...] = (16, 32, 64)
    conv_kernels: tuple[int, ...] = (5, 5, 3)
    conv_strides: tuple[int, ...] = (2, 2, 2)
    hidden: tuple[int, ...] = (256, 64)  # MLP layers of the (policy's, or shared) trunk
    activation: str = "tanh"  # of the MLP layers
    shared_trunk: bool = True  # one trunk for mean and value (the seed's); False: a value trunk of its own
    value_hidden: tuple[int, ...] = ()  # MLP layers of a separate value trunk; () = the same as `hidden`
    log_std: str = "global"  # global | per_dim | state
    pool: int = 1  # pixel: average-pool factor applied to the image first (1 = full resolution)
    mirror: tuple[float, ...] = ()  # pixel: per action dim, -1 or +1 under a left-right image flip; () = no symmetry
    dtype: str = "float32"  # compute dtype: float32 or bfloat16 (params stay float32)


def check(cfg: NetworkConfig) -> None:
    if cfg.kind not in KINDS:
        raise ConfigError(f"network.kind = {cfg.kind!r}; valid: {', '.join(KINDS)}")
    if cfg.log_std not in LOG_STD_MODES:
        raise ConfigError(f"network.log_std = {cfg.log_std!r}; valid: {', '.join(LOG_STD_MODES)}")
    if cfg.activation not in ACTIVATIONS:
        raise ConfigError(f"network.activation = {cfg.activation!r}; valid: {', '.join(ACTIVATIONS)}")
    if not (len(cfg.conv_features) == len(cfg.conv_kernels) == len(cfg.conv_strides)):
        raise ConfigError("network.conv_features, conv_kernels and conv_strides must have the same length")
    if cfg.mirror and (cfg.kind != "pixel" or any(m not in (-1.0, 1.0) for m in cfg.mirror)):
        raise ConfigError(f"network.mirror = {list(cfg.mirror)}: it needs network.kind=pixel and one -1 or +1 per action "
                          "dimension (-1: the action changes sign when the image is mirrored left-right); [] = off")
    if cfg.value_hidden and cfg.shared_trunk:
        raise ConfigError("network.value_hidden sizes a separate value trunk: set network.shared_trunk=false too")


class PixelTrunk(nn.Module):
    """Strided ReLU convs then an MLP: NCHW frames in [0, 1] -> features."""

    conv_features: Sequence[int] = (16, 32, 64)
    conv_kernels: Sequence[int] = (5, 5, 3)
    conv_strides: Sequence[int] = (2, 2, 2)
    hidden: Sequence[int] = (256, 64)
    pool: int = 1
    dtype: str = "float32"
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        dtype = jnp.dtype(self.dtype)
        x = jnp.transpose(obs, (0, 2, 3, 1)).astype(dtype)
        if self.pool > 1:  # average pooling as a reshape: exports to ONNX as Reshape + ReduceMean
            n, h, w, c = x.shape
            p = self.pool
            x = x.reshape(n, h // p, p, w // p, p, c).mean(axis=(2, 4))
        for features, kernel, stride in zip(self.conv_features, self.conv_kernels, self.conv_strides):
            pad = kernel // 2  # PyTorch-style padding: 120x160 -> 60x80 -> 30x40 -> 15x20
            x = nn.Conv(features, (kernel, kernel), (stride, stride), padding=((pad, pad), (pad, pad)), dtype=dtype)(x)
            x = nn.relu(x)
        x = x.reshape((x.shape[0], -1))
        for width in self.hidden:
            x = ACTIVATIONS[self.activation](nn.Dense(width, dtype=dtype)(x))
        return x

    @classmethod
    def from_config(cls, cfg: NetworkConfig, hidden: Sequence[int] | None = None) -> "PixelTrunk":
        return cls(cfg.conv_features, cfg.conv_kernels, cfg.conv_strides, cfg.hidden if hidden is None else hidden,
                   cfg.pool, cfg.dtype, cfg.activation)


class MLPTrunk(nn.Module):
    """Flat vector observations [B, D] -> features."""

    hidden: Sequence[int] = (256, 256)
    activation: str = "swish"
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs.reshape((obs.shape[0], -1)).astype(jnp.dtype(self.dtype))
        for width in self.hidden:
            x = ACTIVATIONS[self.activation](nn.Dense(width, dtype=jnp.dtype(self.dtype))(x))
        return x


def make_trunk(cfg: NetworkConfig, hidden: Sequence[int] | None = None) -> nn.Module:
    if cfg.kind == "pixel":
        return PixelTrunk.from_config(cfg, hidden)
    return MLPTrunk(tuple(cfg.hidden if hidden is None else hidden), cfg.activation, cfg.dtype)


class ActorCritic(nn.Module):
    """Mean (and, with `log_std="state"`, scale) head and value head over one or two trunks."""

    trunk: nn.Module
    value_trunk: nn.Module | None = None  # None: the value head reads `trunk`'s features
    action_size: int = 1
    log_std_mode: str = "global"
    std_init: float = 0.35
    mirror: tuple[float, ...] = ()  # NetworkConfig.mirror

    @classmethod
    def from_config(cls, cfg: NetworkConfig, action_size: int = 1, std_init: float = 0.35) -> "ActorCritic":
        check(cfg)
        if cfg.mirror and len(cfg.mirror) != action_size:
            raise ConfigError(f"network.mirror has {len(cfg.mirror)} entries for {action_size} action dimension(s): give one per dimension")
        value_trunk = None if cfg.shared_trunk else make_trunk(cfg, cfg.value_hidden or cfg.hidden)
        return cls(make_trunk(cfg), value_trunk, action_size, cfg.log_std, std_init, tuple(cfg.mirror))

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        x = self.trunk(obs)
        x_flip = self.trunk(jnp.flip(obs, axis=-1)) if self.mirror else None  # the same trunk, its parameters shared
        dtype = x.dtype
        a = self.action_size
        # Layer order (mean head, value head, then the state std head) keeps the seed network's
        # parameter names of earlier checkpoints: Dense_0 is the mean, Dense_1 the value.
        mean_head = nn.Dense(a, dtype=dtype, kernel_init=nn.initializers.orthogonal(0.01))
        mu = mean_head(x).astype(jnp.float32)
        if self.mirror:
            mu = 0.5 * (mu + jnp.asarray(self.mirror, jnp.float32) * mean_head(x_flip).astype(jnp.float32))
        features = x if self.value_trunk is None else self.value_trunk(obs)
        value = nn.Dense(1, dtype=dtype)(features)[:, 0].astype(jnp.float32)
        if self.log_std_mode == "state":
            # softplus(raw) + floor, with raw initialised so that the scale starts at std_init
            raw_init = math.log(math.expm1(max(self.std_init - STATE_STD_MIN, 1e-6)))
            std_head = nn.Dense(a, dtype=dtype, kernel_init=nn.initializers.orthogonal(0.01),
                                bias_init=nn.initializers.constant(raw_init))
            raw = std_head(x).astype(jnp.float32)
            if self.mirror:
                raw = 0.5 * (raw + std_head(x_flip).astype(jnp.float32))
            log_std = jnp.log(jax.nn.softplus(raw) + STATE_STD_MIN)
        else:
            shape = (1,) if self.log_std_mode == "global" else (a,)
            log_std = jnp.broadcast_to(self.param("log_std", nn.initializers.constant(math.log(self.std_init)), shape), mu.shape)
        return mu, log_std, value

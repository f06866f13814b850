"""ACT (Zhao et al. 2023) in Flax, as seed 001 builds it: one readable module.

    image [B, H, W, 3] --ResNet-18--> [B, H/32, W/32, 512] --1x1--> d_model --+ 2-D sin pos--> visual tokens
    (state, action chunk) --CVAE encoder (CLS + state + chunk tokens)--> mu, logvar --> z   (training)
                                                                          z = 0           (inference)
    [visual tokens, state token, z token] --fuser (self-attention)--> memory
    chunk learned queries --decoder (self + cross attention, no causal mask)--> [B, chunk, 5]

Loss: L1 over the real (unpadded) steps of the chunk + beta * KL(q(z | state, actions) || N(0, I)).
Everything works in normalised units; `Normalizer` maps joint degrees in and out, and
`predict_chunk` is the deployable function (image in [0, 1] + state in degrees -> degrees).

The backbone uses frozen batch norm (as ACT and DETR do): running statistics are constants in
the `batch_stats` collection, never updated, so training is a pure function of the params.
Random init by default; `load_torchvision_resnet18` fills it from a local torchvision state
dict saved as .npz (no downloads at run time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ACTConfig:
    """Seed sizes by default (18.7M parameters at 480x640)."""

    chunk_size: int = 50
    d_model: int = 256
    n_heads: int = 8
    ff_mult: int = 4
    cvae_layers: int = 4
    fuser_layers: int = 4
    decoder_layers: int = 1
    latent_dim: int = 32
    dropout: float = 0.1
    state_dim: int = 5
    image_height: int = 480
    image_width: int = 640
    backbone_width: int = 64  # ResNet-18's stem width; 64 is torchvision's (smaller only for tests)
    kl_weight: float = 10.0


# ----------------------------------------------------------------------------- ResNet-18


class FrozenBatchNorm(nn.Module):
    """y = (x - mean) / sqrt(var + eps) * scale + bias, with mean/var fixed constants."""

    zero_init: bool = False
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.zeros if self.zero_init else nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        mean = self.variable("batch_stats", "mean", jnp.zeros, (c,)).value
        var = self.variable("batch_stats", "var", jnp.ones, (c,)).value
        return (x - mean) * jax.lax.rsqrt(var + self.eps) * scale + bias


def _conv(features: int, k: int, stride: int, pad: int, name: str) -> nn.Conv:
    return nn.Conv(features, (k, k), (stride, stride), padding=((pad, pad), (pad, pad)), use_bias=False,
                   kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"), name=name)


def max_pool_3x3_stride2(x: jax.Array) -> jax.Array:
    """torchvision's stem pool (3x3, stride 2, pad 1) over NHWC, the same numbers as
    `nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))`: max pooling pads with -inf, so
    padding explicitly with -inf and pooling VALID is the identical computation. Written this way
    for ONNX export: jax2onnx's `nn.max_pool` takes only "SAME"/"VALID" ("SAME" pads (0, 1), not
    (1, 1)), and its `lax.reduce_window` lowering pools all four axes, which onnxruntime refuses."""
    x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    return nn.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding="VALID")


class BasicBlock(nn.Module):
    features: int
    stride: int = 1

    @nn.compact
    def __call__(self, x):
        y = nn.relu(FrozenBatchNorm(name="bn1")(_conv(self.features, 3, self.stride, 1, "conv1")(x)))
        # zero-init residual (torchvision's zero_init_residual): a random-init net starts as identity
        y = FrozenBatchNorm(zero_init=True, name="bn2")(_conv(self.features, 3, 1, 1, "conv2")(y))
        if self.stride != 1 or x.shape[-1] != self.features:
            x = FrozenBatchNorm(name="downsample_1")(_conv(self.features, 1, self.stride, 0, "downsample_0")(x))
        return nn.relu(x + y)


class ResNet18(nn.Module):
    """torchvision's resnet18 without avgpool and fc: [B, H, W, 3] -> [B, H/32, W/32, 8 * width].
    Module names mirror torchvision's (`layer1.0.conv1` is `layer1_0/conv1`)."""

    width: int = 64

    @nn.compact
    def __call__(self, x):
        x = nn.relu(FrozenBatchNorm(name="bn1")(_conv(self.width, 7, 2, 3, "conv1")(x)))
        x = max_pool_3x3_stride2(x)
        for layer in range(4):
            for block in range(2):
                stride = 2 if layer > 0 and block == 0 else 1
                x = BasicBlock(self.width * 2**layer, stride, name=f"layer{layer + 1}_{block}")(x)
        return x


def load_torchvision_resnet18(path: str | Path, variables: dict, prefix: str = "") -> dict:
    """Copy a torchvision resnet18 state dict (an .npz of `layer1.0.conv1.weight`-style arrays,
    e.g. `np.savez(f, **{k: v.numpy() for k, v in model.state_dict().items()})`) into the
    backbone of `variables` ({"params", "batch_stats"}). Conv kernels go OIHW -> HWIO; `fc.*`
    and `num_batches_tracked` are skipped; any other name or shape mismatch is an error."""
    params = jax.tree.map(np.asarray, dict(variables["params"]))
    stats = jax.tree.map(np.asarray, dict(variables["batch_stats"]))
    pb, sb = params["backbone"], stats["backbone"]
    bn_slot = {"weight": ("params", "scale"), "bias": ("params", "bias"),
               "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}
    loaded = 0
    with np.load(path) as f:
        for full in f.files:
            name = full[len(prefix):] if prefix and full.startswith(prefix) else full
            parts = name.split(".")
            if parts[0] == "fc" or parts[-1] == "num_batches_tracked":
                continue
            value = f[full]
            # layer1.0.conv1.weight -> ["layer1_0", "conv1"], "weight"; downsample.0 -> downsample_0
            mods, leaf = parts[:-1], parts[-1]
            if mods[0].startswith("layer"):
                mods = [f"{mods[0]}_{mods[1]}"] + mods[2:]
            if mods[-2:-1] == ["downsample"]:
                mods = mods[:-2] + [f"downsample_{mods[-1]}"]
            is_conv = mods[-1].startswith("conv") or mods[-1] == "downsample_0"
            if is_conv and leaf == "weight":
                tree, key, value = pb, "kernel", value.transpose(2, 3, 1, 0)
            elif leaf in bn_slot:
                coll, key = bn_slot[leaf]
                tree = pb if coll == "params" else sb
            else:
                raise ValueError(f"{full}: not a resnet18 parameter this backbone has")
            node = tree
            for m in mods:
                if m not in node:
                    raise ValueError(f"{full}: no module {'/'.join(mods)} in the Flax backbone")
                node = node[m]
            if node[key].shape != value.shape:
                raise ValueError(f"{full}: shape {value.shape} does not fit {'/'.join(mods)}/{key} {node[key].shape} (backbone_width must be 64)")
            node[key] = value.astype(node[key].dtype)
            loaded += 1
    if loaded == 0:
        raise ValueError(f"{path}: no resnet18 arrays found (prefix {prefix!r})")
    return {**variables, "params": params, "batch_stats": stats}


# ----------------------------------------------------------------------------- transformer


def sinusoidal_2d(h: int, w: int, d: int) -> jnp.ndarray:
    """[h * w, d] position embedding: the first d/2 channels encode the row, the rest the column,
    each as sin/cos pairs at geometric frequencies (Transformer / DETR style)."""
    half = d // 2
    freq = 1.0 / (10000.0 ** (np.arange(0, half, 2) / half))

    def axis(n):
        pos = np.arange(n)[:, None] * freq[None]
        out = np.zeros((n, half))
        out[:, 0::2], out[:, 1::2] = np.sin(pos), np.cos(pos)
        return out

    ys, xs = axis(h), axis(w)
    grid = np.concatenate([np.repeat(ys[:, None], w, 1), np.repeat(xs[None], h, 0)], axis=-1)
    return jnp.asarray(grid.reshape(h * w, 2 * half), jnp.float32)


class Attention(nn.Module):
    """Multi-head attention that also returns its weights [B, heads, Lq, Lk]."""

    d_model: int
    n_heads: int
    dropout: float

    @nn.compact
    def __call__(self, q_in, kv_in, key_mask=None, train: bool = False):
        b, lq, _ = q_in.shape
        hd = self.d_model // self.n_heads
        split = lambda x: x.reshape(x.shape[0], x.shape[1], self.n_heads, hd)  # noqa: E731
        q = split(nn.Dense(self.d_model, name="q")(q_in))
        k = split(nn.Dense(self.d_model, name="k")(kv_in))
        v = split(nn.Dense(self.d_model, name="v")(kv_in))
        logits = jnp.einsum("bqhc,bkhc->bhqk", q, k) / math.sqrt(hd)
        if key_mask is not None:  # True = attend
            logits = jnp.where(key_mask[:, None, None, :], logits, -1e9)
        weights = jax.nn.softmax(logits, axis=-1)
        dropped = nn.Dropout(self.dropout, deterministic=not train)(weights)
        out = jnp.einsum("bhqk,bkhc->bqhc", dropped, v).reshape(b, lq, self.d_model)
        return nn.Dense(self.d_model, name="out")(out), weights


class FeedForward(nn.Module):
    d_model: int
    hidden: int
    dropout: float

    @nn.compact
    def __call__(self, x, train: bool = False):
        x = nn.relu(nn.Dense(self.hidden)(x))
        x = nn.Dropout(self.dropout, deterministic=not train)(x)
        return nn.Dense(self.d_model)(x)


class EncoderLayer(nn.Module):
    """Post-norm self-attention block (PyTorch's TransformerEncoderLayer, ReLU, dropout)."""

    cfg: ACTConfig

    @nn.compact
    def __call__(self, x, mask=None, train: bool = False):
        c = self.cfg
        drop = lambda y: nn.Dropout(c.dropout, deterministic=not train)(y)  # noqa: E731
        a, _ = Attention(c.d_model, c.n_heads, c.dropout, name="self_attn")(x, x, mask, train)
        x = nn.LayerNorm(name="norm1")(x + drop(a))
        f = FeedForward(c.d_model, c.d_model * c.ff_mult, c.dropout, name="ff")(x, train)
        return nn.LayerNorm(name="norm2")(x + drop(f))


class DecoderLayer(nn.Module):
    """Post-norm self-attention over the queries (no causal mask), then cross-attention to the
    fuser output; the cross-attention weights are sown into `intermediates` for plots."""

    cfg: ACTConfig

    @nn.compact
    def __call__(self, x, memory, train: bool = False):
        c = self.cfg
        drop = lambda y: nn.Dropout(c.dropout, deterministic=not train)(y)  # noqa: E731
        a, _ = Attention(c.d_model, c.n_heads, c.dropout, name="self_attn")(x, x, None, train)
        x = nn.LayerNorm(name="norm1")(x + drop(a))
        a, w = Attention(c.d_model, c.n_heads, c.dropout, name="cross_attn")(x, memory, None, train)
        self.sow("intermediates", "cross_attention", w)
        x = nn.LayerNorm(name="norm2")(x + drop(a))
        f = FeedForward(c.d_model, c.d_model * c.ff_mult, c.dropout, name="ff")(x, train)
        return nn.LayerNorm(name="norm3")(x + drop(f))


# ----------------------------------------------------------------------------- ACT


class CVAEEncoder(nn.Module):
    """(state, action chunk) -> mu, logvar of the style latent; training only."""

    cfg: ACTConfig

    @nn.compact
    def __call__(self, state, actions, pad_mask, train: bool = False):
        c = self.cfg
        b = state.shape[0]
        cls = self.param("cls_token", nn.initializers.normal(0.02), (1, 1, c.d_model))
        seq = jnp.concatenate([
            jnp.broadcast_to(cls, (b, 1, c.d_model)),
            nn.Dense(c.d_model, name="state_proj")(state)[:, None],
            nn.Dense(c.d_model, name="action_proj")(actions),
        ], axis=1)
        seq = seq + nn.Embed(2 + c.chunk_size, c.d_model, name="pos_embed")(jnp.arange(seq.shape[1]))
        # padded steps past the episode end carry no style: they are hidden from attention
        keep = jnp.concatenate([jnp.ones((b, 2), bool), ~pad_mask], axis=1)
        for i in range(c.cvae_layers):
            seq = EncoderLayer(c, name=f"layer{i}")(seq, keep, train)
        cls_out = seq[:, 0]
        return nn.Dense(c.latent_dim, name="mu")(cls_out), nn.Dense(c.latent_dim, name="logvar")(cls_out)


class ACT(nn.Module):
    """The whole policy in normalised units. `actions`/`pad_mask` given and train=True: the CVAE
    encodes z (reparameterised, rng stream "latent"); otherwise z = 0 (inference)."""

    cfg: ACTConfig

    @nn.compact
    def __call__(self, image, state, actions=None, pad_mask=None, train: bool = False):
        c = self.cfg
        b = image.shape[0]
        feat = ResNet18(c.backbone_width, name="backbone")(image)
        feat = nn.Conv(c.d_model, (1, 1), name="proj")(feat)
        h, w = feat.shape[1], feat.shape[2]
        visual = feat.reshape(b, h * w, c.d_model) + sinusoidal_2d(h, w, c.d_model)[None]

        if actions is not None and train:
            mu, logvar = CVAEEncoder(c, name="cvae")(state, actions, pad_mask, train)
            eps = jax.random.normal(self.make_rng("latent"), mu.shape)
            z = mu + jnp.exp(0.5 * logvar) * eps
        else:
            mu = logvar = jnp.zeros((b, c.latent_dim))
            z = jnp.zeros((b, c.latent_dim))

        tokens = jnp.concatenate([
            visual,
            nn.Dense(c.d_model, name="fuser_state_proj")(state)[:, None],
            nn.Dense(c.d_model, name="fuser_z_proj")(z)[:, None],
        ], axis=1)
        for i in range(c.fuser_layers):
            tokens = EncoderLayer(c, name=f"fuser{i}")(tokens, None, train)

        queries = jnp.broadcast_to(nn.Embed(c.chunk_size, c.d_model, name="query_embed").embedding, (b, c.chunk_size, c.d_model))
        x = queries
        for i in range(c.decoder_layers):
            x = DecoderLayer(c, name=f"decoder{i}")(x, tokens, train)
        return nn.Dense(c.state_dim, name="action_head")(x), mu, logvar


# ----------------------------------------------------------------------------- loss


def masked_l1(pred: jax.Array, target: jax.Array, pad_mask: jax.Array) -> jax.Array:
    """Mean |pred - target| over real steps only; `pad_mask` [B, chunk] is True where padded."""
    valid = (~pad_mask)[..., None].astype(pred.dtype)
    return jnp.sum(jnp.abs(pred - target) * valid) / (jnp.sum(valid) * pred.shape[-1])


def kl_standard_normal(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(mu, exp(logvar)) || N(0, 1)), averaged over batch and latent dims (as the seed)."""
    return -0.5 * jnp.mean(1.0 + logvar - mu**2 - jnp.exp(logvar))


@struct.dataclass
class Normalizer:
    """Per-joint mean/std of states and actions (degrees), fitted on the demonstrations."""

    state_mean: jax.Array
    state_std: jax.Array
    action_mean: jax.Array
    action_std: jax.Array

    @staticmethod
    def fit(states: np.ndarray, actions: np.ndarray, min_std: float = 1e-2) -> "Normalizer":
        s = np.asarray(states, np.float64).reshape(-1, states.shape[-1])
        a = np.asarray(actions, np.float64).reshape(-1, actions.shape[-1])
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return Normalizer(f(s.mean(0)), f(np.maximum(s.std(0), min_std)), f(a.mean(0)), f(np.maximum(a.std(0), min_std)))

    @staticmethod
    def fit_episodes(data: dict, min_std: float = 1e-2) -> "Normalizer":
        """`fit` over the recorded frames of padded episodes (`tasks/arm/demos.read_episodes`'
        layout: state and action [E, T, 5], length [E]); padding never enters the statistics."""
        recorded = np.arange(np.shape(data["state"])[1])[None] < np.asarray(data["length"])[:, None]
        return Normalizer.fit(np.asarray(data["state"])[recorded], np.asarray(data["action"])[recorded], min_std)


def preprocess_image(image01: jax.Array) -> jax.Array:
    """RGB in [0, 1], [..., H, W, 3] -> ImageNet-normalised (what the ResNet weights expect)."""
    return (image01 - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def loss_fn(model: ACT, params, batch_stats, norm: Normalizer, batch: dict, rng: jax.Array):
    """Training loss on one batch: image uint8 [B, H, W, 3], state deg [B, 5], actions deg
    [B, chunk, 5], pad_mask [B, chunk]. Returns (loss, {"l1", "kl", "loss"})."""
    c = model.cfg
    image = preprocess_image(batch["image"].astype(jnp.float32) / 255.0)
    state = (batch["state"] - norm.state_mean) / norm.state_std
    target = (batch["actions"] - norm.action_mean) / norm.action_std
    k_drop, k_lat = jax.random.split(rng)
    pred, mu, logvar = model.apply({"params": params, "batch_stats": batch_stats}, image, state, target,
                                   batch["pad_mask"], train=True, rngs={"dropout": k_drop, "latent": k_lat})
    l1 = masked_l1(pred, target, batch["pad_mask"])
    kl = kl_standard_normal(mu, logvar)
    loss = l1 + c.kl_weight * kl
    return loss, {"loss": loss, "l1": l1, "kl": kl}


def predict_chunk(model: ACT, variables: dict, norm: Normalizer, image01: jax.Array, state_deg: jax.Array,
                  with_attention: bool = False):
    """The deployable policy: image RGB [B, H, W, 3] in [0, 1] + joint state [B, 5] in degrees
    -> action chunk [B, chunk, 5] in degrees (z = 0). With `with_attention`, also the decoder's
    cross-attention weights [layers][B, heads, chunk, tokens] (tokens: visual..., state, z)."""
    image = preprocess_image(image01)
    state = (state_deg - norm.state_mean) / norm.state_std
    out, inter = model.apply(variables, image, state, train=False, mutable=["intermediates"])
    actions = out[0] * norm.action_std + norm.action_mean
    if with_attention:
        layers = sorted(k for k in inter["intermediates"] if k.startswith("decoder"))
        return actions, [inter["intermediates"][k]["cross_attention"][0] for k in layers]
    return actions


def init_variables(model: ACT, rng: jax.Array) -> dict:
    """Random-init params and the frozen-BN constants, with the CVAE included."""
    c = model.cfg
    image = jnp.zeros((1, c.image_height, c.image_width, 3))
    state = jnp.zeros((1, c.state_dim))
    actions = jnp.zeros((1, c.chunk_size, c.state_dim))
    pad = jnp.zeros((1, c.chunk_size), bool)
    k1, k2, k3 = jax.random.split(rng, 3)
    init = jax.jit(lambda r: model.init(r, image, state, actions, pad, train=True))  # eager init is slow
    return dict(init({"params": k1, "dropout": k2, "latent": k3}))


def param_count(params: Any) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


def token_grid(cfg: ACTConfig) -> tuple[int, int]:
    """The visual token grid the backbone produces at the configured image size (15x20 at 480x640)."""
    shape = jax.eval_shape(lambda x: ResNet18(8).init_with_output(jax.random.PRNGKey(0), x)[0],
                           jax.ShapeDtypeStruct((1, cfg.image_height, cfg.image_width, 3), jnp.float32))
    return int(shape.shape[1]), int(shape.shape[2])

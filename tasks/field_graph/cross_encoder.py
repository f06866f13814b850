"""Model 3, the cross-encoder: scene vector s + text + image (+ pusher position) -> action (6, tanh).

Architecture (seed Section 7): scene projection MLP + LayerNorm; a small pre-LN text transformer
over the generator-vocabulary tokens (text.py; the <cls> output is the text embedding); an image
CNN (three strided convs, global average pool, MLP); multi-head attention over the token
sequence [scene, text, image, pusher] and a residual MLP on the scene token's output feed the
action head (256 -> 64 -> 6, tanh). The pusher token (its position, in decimetres) is an
addition: a closed-loop reach policy must know where its end-effector is.

Phase A (alignment): CLIP's symmetric InfoNCE between scene and text embeddings, the text
generated from ground truth (text.describe), with a learned logit scale (init 1/0.07, clipped at
100); plus `image_weight` times the same loss between scene and image embeddings (the seed's
three-way alignment: the image is grounded to s as well).

Phase B (behaviour cloning): MSE between the action head and the scripted reach demonstrator
(demos.py). The alignment layers (scene projection, text and image encoders, logit scale) are
frozen; `ACTION_PARTS` (pusher embedding, fusion attention and MLP, action head) train.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjxlab.tasks.field_graph import demos as demos_lib
from mjxlab.tasks.field_graph import text as text_lib
from mjxlab.tasks.field_graph import vectorizer as vec_lib

ACTION_PARTS = ("pusher_embedding", "fuse_attention", "fuse_mlp", "fuse_norm", "action_head")
MAX_LOGIT_SCALE = math.log(100.0)


@dataclasses.dataclass(frozen=True)
class CrossEncoderConfig:
    embed_dim: int = 512
    text_dim: int = 256
    text_heads: int = 4
    text_layers: int = 2
    text_ff: int = 512
    image_features: tuple[int, ...] = (32, 64, 128)
    image_kernels: tuple[int, ...] = (7, 3, 3)
    image_strides: tuple[int, ...] = (4, 2, 2)
    fuse_heads: int = 8
    action_hidden: tuple[int, ...] = (256, 64)
    temperature_init: float = 0.07
    image_weight: float = 1.0  # phase A: weight of the scene-image alignment term


class TextBlock(nn.Module):
    dim: int
    heads: int
    ff: int

    @nn.compact
    def __call__(self, x, real):
        mask = nn.make_attention_mask(real, real)
        y = nn.LayerNorm()(x)
        x = x + nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.dim)(y, y, mask=mask)
        y = nn.LayerNorm()(x)
        return x + nn.Dense(self.dim)(nn.relu(nn.Dense(self.ff)(y)))


class CrossEncoder(nn.Module):
    cfg: CrossEncoderConfig
    max_text_length: int

    def setup(self):
        c, E = self.cfg, self.cfg.embed_dim
        self.scene_projection = nn.Sequential([nn.Dense(E), nn.relu, nn.Dense(E)])
        self.scene_norm = nn.LayerNorm()
        self.token_embedding = nn.Embed(text_lib.VOCAB_SIZE, c.text_dim)
        self.text_position = self.param("text_position", nn.initializers.normal(0.02), (self.max_text_length, c.text_dim))
        self.text_blocks = [TextBlock(c.text_dim, c.text_heads, c.text_ff) for _ in range(c.text_layers)]
        self.text_out_norm = nn.LayerNorm()
        self.text_projection = nn.Dense(E)
        self.text_norm = nn.LayerNorm()
        self.image_convs = [nn.Conv(f, (k, k), (s, s), padding=[(k // 2, k // 2)] * 2)
                            for f, k, s in zip(c.image_features, c.image_kernels, c.image_strides)]
        self.image_projection = nn.Sequential([nn.Dense(E), nn.relu, nn.Dense(E)])
        self.image_norm = nn.LayerNorm()
        self.logit_scale = self.param("logit_scale", nn.initializers.constant(math.log(1.0 / c.temperature_init)), ())
        # action path (the only part phase B trains)
        self.pusher_embedding = nn.Dense(E)
        self.fuse_attention = nn.MultiHeadDotProductAttention(num_heads=c.fuse_heads, qkv_features=E)
        self.fuse_mlp = nn.Sequential([nn.Dense(E), nn.relu, nn.Dense(E)])
        self.fuse_norm = nn.LayerNorm()
        layers = []
        for width in c.action_hidden:
            layers += [nn.Dense(width), nn.relu]
        self.action_head = nn.Sequential([*layers, nn.Dense(demos_lib.ACTION_DIM), jnp.tanh])

    def encode_scene(self, s):
        return self.scene_norm(self.scene_projection(s))

    def encode_text(self, tokens):
        """tokens [B, L] int (L <= max_text_length, <cls> first) -> [B, E]."""
        real = tokens != text_lib.PAD_ID
        x = self.token_embedding(tokens) + self.text_position[: tokens.shape[1]]
        for block in self.text_blocks:
            x = block(x, real)
        return self.text_norm(self.text_projection(self.text_out_norm(x[:, 0])))

    def encode_image(self, image):
        x = image
        for conv in self.image_convs:
            x = nn.relu(conv(x))
        return self.image_norm(self.image_projection(x.mean((1, 2))))

    def act(self, scene_emb, text_emb, image_emb, pusher):
        """Embeddings [B, E] and pusher positions [B, 3] (m, world) -> (action [B, 6], fused [B, E])."""
        tokens = jnp.stack([scene_emb, text_emb, image_emb, self.pusher_embedding(pusher / 0.1)], 1)
        f = self.fuse_attention(tokens, tokens)[:, 0]
        fused = self.fuse_norm(f + self.fuse_mlp(f))
        return self.action_head(fused), fused

    def __call__(self, s, tokens, image, pusher):
        se, te, ie = self.encode_scene(s), self.encode_text(tokens), self.encode_image(image)
        action, fused = self.act(se, te, ie, pusher)
        return {"action": action, "scene_emb": se, "text_emb": te, "image_emb": ie, "fused": fused,
                "logit_scale": self.logit_scale}

    def temperature(self):
        return jnp.exp(-jnp.minimum(self.logit_scale, MAX_LOGIT_SCALE))


def clip_loss(a: jax.Array, b: jax.Array, temperature) -> jax.Array:
    """CLIP's symmetric InfoNCE: row i of a and row i of b are the pair, the rest negatives."""
    return vec_lib.symmetric_info_nce(a, b, temperature)


def alignment_loss(scene_emb, text_emb, image_emb, temperature, image_weight: float) -> tuple[jax.Array, dict]:
    text = clip_loss(scene_emb, text_emb, temperature)
    image = clip_loss(scene_emb, image_emb, temperature)
    return text + image_weight * image, {"scene_text": text, "scene_image": image}


def action_loss(predicted, expert) -> jax.Array:
    return jnp.mean((predicted - expert) ** 2)

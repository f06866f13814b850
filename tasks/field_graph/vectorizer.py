"""Model 2, the state vectorizer: structured state (Phi + G) -> scene vector s (512, LayerNorm).

Architecture (seed Section 7): node embeddings of (z_i, pose_i, e_i, physics_i), three GNN layers
whose messages j -> i are weighted by the contact probability p_ij and masked by the sender's
existence e_j (node states are multiplied by e_i after each layer), then attention pooling with
weights proportional to e_j * exp(q . k_j) and a projection + LayerNorm. A node with e = 0 has no
influence on s at all (tested). The pooling query is the existence-weighted mean node, and a node
sends no message to itself.

Training: InfoNCE between the scene vectors of two camera views of the same scene (positives);
the other scenes of the batch are negatives; symmetric in the two views.

Hard negatives and why the input carries physics. A hard negative is the same scene with every
object's material swapped (data.swap_materials): its images are pixel-identical, so a vectorizer
that only sees the encoder's output of those images *cannot* tell it apart, and the InfoNCE term
for it would be stuck at log 2. The physics therefore enters through the node input
`physics_i` = per-object material beliefs (ln density, friction; data.physics_features), what an
interaction-calibrated posterior reports (experiment B's push likelihood; Level 2 of the seed's
curriculum). In training it is the ground truth of the object the slot is matched to, plus
Gaussian noise of `physics_noise`. The hard negative keeps z, pose, edges (same images, same
encoder output) and changes only this channel, so the loss can only separate it by encoding the
material beliefs in s; the physics probe then checks that s carries mass and friction.
`physics_input: none` zeroes the channel (a vision-only s) and then hard negatives are refused
(ConfigError) because they are indistinguishable from the positive.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.config import ConfigError

PHYSICS_INPUTS = ("measured", "none")
PHYSICS_DIM = 2


@dataclasses.dataclass(frozen=True)
class VectorizerConfig:
    hidden: int = 256
    output_dim: int = 512
    layers: int = 3
    attention_dim: int = 64
    physics_input: str = "measured"  # measured | none (see module docstring)
    physics_noise: float = 0.05  # std of the noise on the measured material beliefs
    hard_negatives: bool = True
    temperature: float = 0.1
    probe_ridge: float = 1.0  # ridge strength of the linear physics probe (standardised features)


def check(cfg: VectorizerConfig) -> None:
    if cfg.physics_input not in PHYSICS_INPUTS:
        raise ConfigError(f"vectorizer.physics_input={cfg.physics_input!r}; use one of {', '.join(PHYSICS_INPUTS)}")
    if cfg.hard_negatives and cfg.physics_input == "none":
        raise ConfigError("vectorizer.hard_negatives=true needs vectorizer.physics_input=measured: a material-swapped "
                          "scene renders identical images, so without a physics input it equals its positive; "
                          "set vectorizer.physics_input=measured or vectorizer.hard_negatives=false")


def _mlp(hidden: int, out: int, name: str) -> nn.Module:
    return nn.Sequential([nn.Dense(hidden), nn.relu, nn.Dense(out)], name=name)


class GNNLayer(nn.Module):
    hidden: int

    @nn.compact
    def __call__(self, h, edge_features, contact_prob, mask):
        """h [B,S,H], edge_features [B,S,S,E], contact_prob [B,S,S], mask [B,S] -> h [B,S,H]."""
        B, S, H = h.shape
        hi = jnp.broadcast_to(h[:, :, None], (B, S, S, H))
        hj = jnp.broadcast_to(h[:, None, :], (B, S, S, H))
        weight = contact_prob * mask[:, None, :] * (1.0 - jnp.eye(S))  # message j -> i
        messages = _mlp(self.hidden, self.hidden, "message")(jnp.concatenate([hi, hj, edge_features], -1))
        incoming = jnp.sum(messages * weight[..., None], axis=2)
        h = nn.LayerNorm()(h + _mlp(self.hidden, self.hidden, "update")(jnp.concatenate([h, incoming], -1)))
        return h * mask[..., None]


class StateVectorizer(nn.Module):
    cfg: VectorizerConfig

    @nn.compact
    def __call__(self, z, pose, existence, edge_features, contact_prob, physics):
        """z [B,S,D], pose [B,S,7], existence [B,S] in [0,1], edge_features [B,S,S,E],
        contact_prob [B,S,S], physics [B,S,2] -> s [B, output_dim]."""
        c = self.cfg
        if c.physics_input == "none":
            physics = jnp.zeros_like(physics)
        mask = existence
        x = jnp.concatenate([z, pose, existence[..., None], physics], -1)
        h = _mlp(c.hidden, c.hidden, "node_embedding")(x) * mask[..., None]
        for i in range(c.layers):
            h = GNNLayer(c.hidden, name=f"gnn_{i}")(h, edge_features, contact_prob, mask)
        mean = jnp.sum(h * mask[..., None], 1) / jnp.maximum(jnp.sum(mask, 1, keepdims=True), 1e-6)
        q = nn.Dense(c.attention_dim, name="pool_query")(mean)
        k = nn.Dense(c.attention_dim, name="pool_key")(h)
        log_mask = jnp.where(mask > 0, jnp.log(jnp.maximum(mask, 1e-30)), -1e30)
        attn = jax.nn.softmax(jnp.einsum("bd,bsd->bs", q, k) / jnp.sqrt(c.attention_dim) + log_mask, axis=-1)
        pooled = jnp.einsum("bs,bsh->bh", attn, h)
        return nn.LayerNorm(name="out_norm")(_mlp(c.hidden, c.output_dim, "project")(pooled))


def node_inputs(enc_out: dict, position_unit: float) -> dict:
    """The vectorizer's graph inputs from an encoder output (batched)."""
    pose = jnp.concatenate([enc_out["pos"] / position_unit, enc_out["quat"]], -1)
    return {"z": enc_out["z"], "pose": pose, "existence": jax.nn.sigmoid(enc_out["exist_logit"]),
            "edge_features": enc_out["edge_features"], "contact_prob": jax.nn.sigmoid(enc_out["contact_logit"])}


def slot_physics(slot_of: jax.Array, physics: jax.Array, exists: jax.Array) -> jax.Array:
    """Per-object material beliefs [N,2] (already noisy) placed on the slots the matching gave
    the objects: [S,2], zeros on slots of no object. ONE scene."""
    S, N = slot_of.shape[0], physics.shape[0]
    return jnp.zeros((S, PHYSICS_DIM)).at[slot_of[:N]].set(physics * exists[:, None])


# ----------------------------------------------------------------------------- contrastive loss


def normalize(x):
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-8)


def info_nce(anchor: jax.Array, positive: jax.Array, temperature, hard_negative: jax.Array | None = None) -> jax.Array:
    """Mean over rows i of -log softmax_i: the positive[i] against every positive[j != i] (the
    batch's other scenes) and, if given, hard_negative[i]. Cosine similarity / temperature."""
    a, p = normalize(anchor), normalize(positive)
    logits = a @ p.T / temperature
    if hard_negative is not None:
        hard = jnp.sum(a * normalize(hard_negative), -1) / temperature
        logits = jnp.concatenate([logits, hard[:, None]], 1)
    return jnp.mean(jax.nn.logsumexp(logits, axis=1) - jnp.diagonal(logits))


def symmetric_info_nce(s_a, s_b, temperature, hard_a=None, hard_b=None) -> jax.Array:
    return 0.5 * (info_nce(s_a, s_b, temperature, hard_b) + info_nce(s_b, s_a, temperature, hard_a))


# ----------------------------------------------------------------------------- metrics (host)


def retrieval_accuracy(queries, keys) -> float:
    """Fraction of rows whose most cosine-similar key is the key of the same index."""
    q = np.asarray(queries, np.float64)
    k = np.asarray(keys, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    k = k / np.maximum(np.linalg.norm(k, axis=-1, keepdims=True), 1e-12)
    return float(np.mean(np.argmax(q @ k.T, axis=1) == np.arange(len(q))))


def hard_negative_accuracy(anchor, positive, hard) -> float:
    """Fraction of scenes whose positive is more similar to the anchor than its hard negative."""
    n = lambda x: np.asarray(x, np.float64) / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)  # noqa: E731
    a, p, h = n(anchor), n(positive), n(hard)
    return float(np.mean((a * p).sum(-1) > (a * h).sum(-1)))


def ridge_probe_r2(features, targets, ridge: float, fit_fraction: float = 0.5) -> np.ndarray:
    """Closed-form ridge regression fitted on the first `fit_fraction` of the rows, R^2 per target
    on the rest. Features are standardised with the fit rows' statistics; intercept unpenalised."""
    x = np.asarray(features, np.float64)
    y = np.asarray(targets, np.float64)
    n_fit = int(len(x) * fit_fraction)
    if n_fit < 2 or len(x) - n_fit < 2:
        raise ValueError(f"ridge probe needs at least 4 rows, got {len(x)}; evaluate on more scenes (eval.scenes)")
    mu, sd = x[:n_fit].mean(0), x[:n_fit].std(0) + 1e-8
    x = (x - mu) / sd
    y_mean = y[:n_fit].mean(0)
    xf, yf = x[:n_fit], y[:n_fit] - y_mean
    w = np.linalg.solve(xf.T @ xf + ridge * np.eye(x.shape[1]), xf.T @ yf)
    pred = x[n_fit:] @ w + y_mean
    res = ((y[n_fit:] - pred) ** 2).sum(0)
    tot = ((y[n_fit:] - y[n_fit:].mean(0)) ** 2).sum(0)
    return 1.0 - res / np.maximum(tot, 1e-12)

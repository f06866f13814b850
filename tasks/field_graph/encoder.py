"""Model 1, the encoder: image -> slots -> (z_i, pose_i, existence_i) nodes + contact edges.

Architecture (seed Section 7): four strided convs -> slot attention (learned initial slots,
`iterations` rounds, GRU update + residual MLP) -> per-slot heads (latent z, pose = position +
unit quaternion, existence logit) and a pairwise edge net (32 edge features + a contact logit).
Two additions to the seed's excerpt, both from the Slot Attention paper: a learned embedding of
the feature-grid coordinates (without it attention pooling is blind to where a feature is, so
slot positions could only come from padding artefacts) and layer norms on inputs and slots.

Training (fully supervised from MuJoCo ground truth): the slots are matched to the ground-truth
objects, padded with "no object" columns to a square [S, S] cost, by the Hungarian algorithm
(`optax.assignment.hungarian_algorithm`) on position + orientation + existence costs; then

    pose      MSE of matched positions (in units of `position_unit`) + quat_weight * (2 - 2|<q, q*>|)
              (the sign-invariant quaternion distance: q and -q are one rotation);
    existence BCE of every slot against "matched to a real object";
    contacts  BCE of the contact logit of every pair of matched slots vs the contact table;
    masks     BCE of each matched slot's attention map (softmax over slots, so in [0, 1]) vs the
              object's segmentation mask averaged onto the feature grid;
    sdf       the belief field (field.py) conditioned on the matched z_i, queried at points in
              the object's local frame, against the analytic SDF (data.sdf_samples), in sdf_unit^2;
    material  the same field's density and friction heads at those points against the catalogue
              (log-normal regression + sigma NLL, `material_weight`), so the query API's grasp
              band has beliefs to read; appearance hides the material, so they stay uncertain.

Symmetric objects make the quaternion target ambiguous (a sphere has no orientation, a box is
symmetric under 180-degree yaw); the quaternion term is therefore weighted low and the
headline metric is the position error.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from mjxlab.config import ConfigError
from mjxlab.tasks.field_graph import data as data_lib
from mjxlab.tasks.field_graph import field as field_lib
from mjxlab.tasks.tabletop import materials as mat_lib


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    image_size: int = 256
    n_slots: int = 8  # >= scenes.max_objects
    slot_dim: int = 128
    latent_dim: int = 128
    attention_dim: int = 64
    iterations: int = 3
    # std of the learned per-slot starting points. Phase 1 sits at uniform attention (mask loss
    # ~0.29, pose error ~11.5 cm) until the slots split the objects, which some runs do after
    # ~1000-2000 steps and others not in 4000. The GRU keeps (1 - z) of a slot's state, so near-zero
    # starts let the first attention round give every slot the same state; larger starts keep them
    # apart. Evidence so far (docs/field_graph/pipeline.md) is too thin to change the default.
    slot_init_scale: float = 0.02
    backbone_features: tuple[int, ...] = (32, 64, 128, 256)
    backbone_kernels: tuple[int, ...] = (7, 5, 3, 3)
    backbone_strides: tuple[int, ...] = (2, 2, 2, 2)
    edge_hidden: int = 64
    edge_dim: int = 32
    position_embedding: bool = True
    position_unit: float = 0.1  # m; the pose head predicts positions in these units


@dataclasses.dataclass(frozen=True)
class EncoderLossConfig:
    pose_weight: float = 1.0
    quat_weight: float = 0.1
    exist_weight: float = 1.0
    contact_weight: float = 1.0
    contact_pos_weight: float = 3.0  # contacts are rare among object pairs
    mask_weight: float = 1.0
    mask_match_weight: float = 0.0  # training's matching also pays the slot's attention vs the object's mask (DETR-style); 0: poses alone
    sdf_weight: float = 1.0
    sdf_points: int = 256  # per matched object per step
    sdf_unit: float = 0.01  # m: the SDF loss counts errors in cm
    sdf_clamp: float = 0.05  # m, DeepSDF truncation
    material_weight: float = 0.1  # density + friction heads of the field (material_terms); 0 = off
    friction_shell: float = 0.005  # m: friction is supervised within this distance of the surface
    uncertainty_weight: float = 0.05  # of the material sigma NLLs (they go negative as sigmas shrink)


def check(cfg: EncoderConfig, max_objects: int) -> None:
    if cfg.n_slots < max_objects:
        raise ConfigError(f"encoder.n_slots={cfg.n_slots} < scenes.max_objects={max_objects}: every object needs "
                          "a slot; raise encoder.n_slots or lower scenes.max_objects")
    n = {len(cfg.backbone_features), len(cfg.backbone_kernels), len(cfg.backbone_strides)}
    if len(n) != 1:
        raise ConfigError("encoder.backbone_features, backbone_kernels and backbone_strides must have the same length")
    stride = total_stride(cfg)
    if cfg.image_size % stride:
        raise ConfigError(f"encoder.image_size={cfg.image_size} is not divisible by the backbone's total stride {stride} "
                          "(masks are averaged onto the feature grid); use a multiple of it")


def total_stride(cfg: EncoderConfig) -> int:
    stride = 1
    for s in cfg.backbone_strides:
        stride *= s
    return stride


def feature_grid(cfg: EncoderConfig) -> int:
    """Side of the backbone's (square) feature grid."""
    return cfg.image_size // total_stride(cfg)


def _grid_coordinates(h: int, w: int) -> jax.Array:
    y, x = jnp.meshgrid(jnp.linspace(0.0, 1.0, h), jnp.linspace(0.0, 1.0, w), indexing="ij")
    return jnp.stack([y, x, 1.0 - y, 1.0 - x], -1)


class SlotAttention(nn.Module):
    n_slots: int
    slot_dim: int
    attention_dim: int
    iterations: int
    init_scale: float  # EncoderConfig.slot_init_scale

    @nn.compact
    def __call__(self, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        """features [B, M, C] -> slots [B, S, D] and the last attention [B, S, M] (sums to 1 over S)."""
        B = features.shape[0]
        init = self.param("slots_init", nn.initializers.normal(self.init_scale), (self.n_slots, self.slot_dim))
        slots = jnp.broadcast_to(init, (B, self.n_slots, self.slot_dim))
        features = nn.LayerNorm(name="input_norm")(features)
        k = nn.Dense(self.attention_dim, use_bias=False, name="key")(features)
        v = nn.Dense(self.slot_dim, use_bias=False, name="value")(features)
        to_q = nn.Dense(self.attention_dim, use_bias=False, name="query")
        slot_norm, mlp_norm = nn.LayerNorm(name="slot_norm"), nn.LayerNorm(name="mlp_norm")
        gru = nn.GRUCell(self.slot_dim, name="gru")
        mlp = nn.Sequential([nn.Dense(self.slot_dim), nn.relu, nn.Dense(self.slot_dim)], name="mlp")
        attn = None
        for _ in range(self.iterations):
            q = to_q(slot_norm(slots))
            logits = jnp.einsum("bsd,bmd->bsm", q, k) / jnp.sqrt(self.attention_dim)
            attn = jax.nn.softmax(logits, axis=1)  # slots compete for each feature
            weights = attn / (attn.sum(-1, keepdims=True) + 1e-8)
            updates = jnp.einsum("bsm,bmd->bsd", weights, v)
            slots, _ = gru(slots, updates)
            slots = slots + mlp(mlp_norm(slots))
        return slots, attn


class Encoder(nn.Module):
    cfg: EncoderConfig

    @nn.compact
    def __call__(self, image: jax.Array) -> dict[str, jax.Array]:
        """image [B, H, W, 3] in [0, 1] -> dict of per-slot and pairwise predictions."""
        c = self.cfg
        x = image
        for f, k, s in zip(c.backbone_features, c.backbone_kernels, c.backbone_strides):
            x = nn.relu(nn.Conv(f, (k, k), (s, s), padding=[(k // 2, k // 2)] * 2)(x))
        B, h, w, C = x.shape
        if c.position_embedding:
            x = x + nn.Dense(C, name="position_embedding")(_grid_coordinates(h, w))
        x = nn.Dense(C)(nn.relu(nn.Dense(C)(x.reshape(B, h * w, C))))
        slots, attn = SlotAttention(c.n_slots, c.slot_dim, c.attention_dim, c.iterations, c.slot_init_scale, name="slot_attention")(x)

        z = nn.Dense(c.latent_dim, name="to_z")(slots)
        pose = nn.Dense(7, name="to_pose")(slots)
        pos = pose[..., :3] * c.position_unit
        quat = pose[..., 3:] + jnp.array([1.0, 0.0, 0.0, 0.0])  # starts at the identity rotation
        quat = quat / jnp.maximum(jnp.linalg.norm(quat, axis=-1, keepdims=True), 1e-6)
        exist_logit = nn.Dense(1, name="to_exist")(slots)[..., 0]

        S = c.n_slots
        pair = jnp.concatenate([jnp.broadcast_to(slots[:, :, None], (B, S, S, c.slot_dim)),
                                jnp.broadcast_to(slots[:, None, :], (B, S, S, c.slot_dim))], -1)
        edges = nn.Dense(c.edge_dim + 1, name="edge_out")(nn.relu(nn.Dense(c.edge_hidden, name="edge_hidden")(pair)))
        contact_logit = edges[..., -1]
        contact_logit = 0.5 * (contact_logit + jnp.swapaxes(contact_logit, 1, 2))  # contact is symmetric
        return {"z": z, "pos": pos, "quat": quat, "exist_logit": exist_logit, "slots": slots,
                "edge_features": edges[..., :-1], "contact_logit": contact_logit, "attention": attn}


# ----------------------------------------------------------------------------- matching


def pad_objects(x: jax.Array, n_slots: int, fill=0) -> jax.Array:
    """Pad the object axis (0) of a ground-truth array to the slot count with "no object" rows."""
    pad = [(0, n_slots - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
    return jnp.pad(x, pad, constant_values=fill)


def matching_cost(pos, quat, exist_logit, gt_pos, gt_quat, gt_exists, position_unit: float, quat_weight: float,
                  attention=None, gt_masks=None, mask_weight: float = 0.0):
    """[S, S] cost of giving slot s ground-truth column j (columns past the objects are "no
    object"): pose distance + BCE(existence = 1) for real objects, BCE(existence = 0) for padding.
    With `attention` [S, M] and the objects' pooled masks `gt_masks` [S, M] (padded), plus
    `mask_weight` x the attention's BCE against the mask: a slot that already looks at an object
    keeps it while the poses say little, so the slots can split the scene."""
    d_pos = jnp.sum(((pos[:, None] - gt_pos[None]) / position_unit) ** 2, -1)
    d_quat = 2.0 - 2.0 * jnp.abs(jnp.einsum("sk,jk->sj", quat, gt_quat))
    real = d_pos + quat_weight * d_quat + jax.nn.softplus(-exist_logit)[:, None]
    if mask_weight and gt_masks is not None:
        attn = jnp.clip(attention, 1e-6, 1.0 - 1e-6)
        real = real + mask_weight * mask_bce(attn[:, None], gt_masks[None])
    empty = jnp.broadcast_to(jax.nn.softplus(exist_logit)[:, None], real.shape)
    return jnp.where(gt_exists[None], real, empty)


def mask_bce(attn: jax.Array, target: jax.Array) -> jax.Array:
    """Mean BCE over feature cells [..., M] of attention (clipped into (0, 1)) against cell coverage."""
    return -(target * jnp.log(attn) + (1.0 - target) * jnp.log1p(-attn)).mean(-1)


def assign(cost: jax.Array) -> jax.Array:
    """Hungarian assignment of a square cost: slot_of[j] = the slot given column j."""
    rows, cols = optax.assignment.hungarian_algorithm(cost)
    return jnp.zeros(cost.shape[1], jnp.int32).at[cols].set(rows.astype(jnp.int32))


def match(out: dict, gt, cfg: EncoderConfig, loss_cfg: EncoderLossConfig, masks: jax.Array | None = None) -> jax.Array:
    """Slot index per padded ground-truth column for ONE scene (vmap over the batch). `masks`
    [N, H, W]: the objects' masks in the encoded view, for loss_cfg.mask_match_weight (training)."""
    S = cfg.n_slots
    use_masks = masks is not None and loss_cfg.mask_match_weight > 0
    pooled = pad_objects(pooled_masks(masks, feature_grid(cfg)), S) if use_masks else None
    cost = matching_cost(out["pos"], out["quat"], out["exist_logit"], pad_objects(gt.pos, S), pad_objects(gt.quat, S, 0.0),
                         pad_objects(gt.exists, S, False), cfg.position_unit, loss_cfg.quat_weight,
                         out["attention"], pooled, loss_cfg.mask_match_weight)
    return assign(jax.lax.stop_gradient(cost))


# ----------------------------------------------------------------------------- losses / metrics


def _bce(logit, target, pos_weight=1.0):
    return pos_weight * target * jax.nn.softplus(-logit) + (1.0 - target) * jax.nn.softplus(logit)


def _masked_mean(x, w):
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def pooled_masks(masks: jax.Array, grid: int) -> jax.Array:
    """[N, H, W] bool -> [N, grid*grid] fraction of each feature cell covered by the object."""
    N, H, W = masks.shape
    m = masks.astype(jnp.float32).reshape(N, grid, H // grid, grid, W // grid)
    return m.mean((2, 4)).reshape(N, grid * grid)


def scene_losses(out: dict, slot_of: jax.Array, scene: data_lib.SceneBatch, view: jax.Array, field_apply, field_params,
                 key: jax.Array, cfg: EncoderConfig, loss_cfg: EncoderLossConfig) -> tuple[jax.Array, dict]:
    """Loss terms for ONE scene seen from camera `view` (`out` = the encoder output of that image
    and `slot_of` its `match`, without the batch axis). Returns (weighted total, terms)."""
    gt = scene.objects
    S, N = cfg.n_slots, gt.shape.shape[0]
    slot_of = slot_of[:N]  # slot of each ground-truth object
    ex = gt.exists.astype(jnp.float32)

    d_pos = jnp.sum(((out["pos"][slot_of] - gt.pos) / cfg.position_unit) ** 2, -1)
    d_quat = 2.0 - 2.0 * jnp.abs(jnp.sum(out["quat"][slot_of] * gt.quat, -1))
    pose = _masked_mean(d_pos + loss_cfg.quat_weight * d_quat, ex)

    is_real = jnp.zeros(S).at[slot_of].max(ex)  # slot matched to a real object
    exist = jnp.mean(_bce(out["exist_logit"], is_real))

    pair_w = ex[:, None] * ex[None, :] * (1.0 - jnp.eye(N))
    contact_logit = out["contact_logit"][slot_of[:, None], slot_of[None, :]]
    contact = _masked_mean(_bce(contact_logit, scene.contacts.astype(jnp.float32), loss_cfg.contact_pos_weight), pair_w)

    grid = feature_grid(cfg)
    target_masks = pooled_masks(scene.masks[view], grid)
    attn = jnp.clip(out["attention"][slot_of], 1e-6, 1.0 - 1e-6)
    mask = _masked_mean(mask_bce(attn, target_masks), ex)

    keys = jax.random.split(key, N)
    points, true_sdf = jax.vmap(lambda k, s, z: data_lib.sdf_samples(k, s, z, loss_cfg.sdf_points))(keys, gt.shape, gt.size)
    # one field pass for the SDF and the material heads (d=None: friction as its 3-axis mean)
    f = jax.vmap(lambda z, p: field_apply(field_params, p, None, None, z))(out["z"][slot_of], points)
    per_object = jax.vmap(lambda pred, true: field_lib.sdf_error(pred, true, loss_cfg.sdf_clamp))(f["sdf_mean"], true_sdf)
    sdf = _masked_mean(per_object, ex) / loss_cfg.sdf_unit**2

    terms = {"pose": pose, "exist": exist, "contact": contact, "mask": mask, "sdf": sdf}
    total = (loss_cfg.pose_weight * pose + loss_cfg.exist_weight * exist + loss_cfg.contact_weight * contact
             + loss_cfg.mask_weight * mask + loss_cfg.sdf_weight * sdf)
    if loss_cfg.material_weight > 0:
        terms |= material_terms(f, true_sdf, gt, ex, loss_cfg)
        total = total + loss_cfg.material_weight * (terms["density"] + terms["friction"] + terms["material_nll"])
    return total, terms


def material_terms(f: dict, true_sdf, gt, ex, loss_cfg: EncoderLossConfig) -> dict:
    """The field's density (at points inside each object) and friction (within `friction_shell`
    of its surface) against the catalogue, as log-normal regressions + sigma NLLs; `f` = the
    field's outputs [N, P] at the SDF sample points. Colour is drawn independently of the
    material, so from pixels alone these beliefs can only learn what shape and size tell about
    the material; their sigmas say how little that is."""
    density = mat_lib.table()["density"][gt.material]
    inside = (true_sdf < 0) * ex[:, None]
    shell = (jnp.abs(true_sdf) < loss_cfg.friction_shell) * ex[:, None]
    dens, dens_nll = field_lib.lognormal_terms(f["density_log_mean"], f["density_log_sigma"],
                                               jnp.broadcast_to(density[:, None], inside.shape), inside)
    fric, fric_nll = field_lib.lognormal_terms(f["friction_log_mean"], f["friction_log_sigma"],
                                               jnp.broadcast_to(gt.friction[:, None], shell.shape), shell)
    return {"density": dens, "friction": fric, "material_nll": loss_cfg.uncertainty_weight * (dens_nll + fric_nll)}


def scene_metrics(out: dict, slot_of: jax.Array, scene: data_lib.SceneBatch, field_apply, field_params, key: jax.Array,
                  cfg: EncoderConfig, loss_cfg: EncoderLossConfig) -> dict:
    """Sums and counts for ONE scene (add them over scenes, then divide): position error (cm),
    contact TP/FP/FN at p > 0.5 over pairs of existing objects, existence accuracy, SDF MAE."""
    gt = scene.objects
    S, N = cfg.n_slots, gt.shape.shape[0]
    ex = gt.exists.astype(jnp.float32)
    err_cm = 100.0 * jnp.linalg.norm(out["pos"][slot_of[:N]] - gt.pos, axis=-1)
    pair_w = (ex[:, None] * ex[None, :] * (1.0 - jnp.eye(N))) * jnp.triu(jnp.ones((N, N)), 1)
    pred = (out["contact_logit"][slot_of[:N, None], slot_of[None, :N]] > 0).astype(jnp.float32)
    true = scene.contacts.astype(jnp.float32)
    exists_padded = pad_objects(gt.exists, S, False)
    exist_ok = (out["exist_logit"][slot_of] > 0) == exists_padded
    points, true_sdf = jax.vmap(lambda k, s, z: data_lib.sdf_samples(k, s, z, loss_cfg.sdf_points))(
        jax.random.split(key, N), gt.shape, gt.size)
    pred_sdf = field_apply(field_params, points, jnp.array([0.0, 0.0, 1.0]), None, out["z"][slot_of[:N], None])["sdf_mean"]
    sdf_abs = jnp.abs(pred_sdf - true_sdf).mean(-1)
    return {"pos_err_cm_sum": jnp.sum(err_cm * ex), "objects": ex.sum(),
            "contact_tp": jnp.sum(pair_w * pred * true), "contact_fp": jnp.sum(pair_w * pred * (1 - true)),
            "contact_fn": jnp.sum(pair_w * (1 - pred) * true),
            "exist_correct": exist_ok.sum().astype(jnp.float32), "slots": jnp.float32(S),
            "sdf_abs_mm_sum": 1000.0 * jnp.sum(sdf_abs * ex)}


def summarize_metrics(sums: dict) -> dict:
    """Host-side: totals over scenes -> the phase-1 metrics."""
    s = {k: float(v) for k, v in sums.items()}
    tp, fp, fn = s["contact_tp"], s["contact_fp"], s["contact_fn"]
    f1 = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) > 0 else 1.0
    return {"pos_err_cm": s["pos_err_cm_sum"] / max(s["objects"], 1.0), "contact_f1": f1,
            "contact_positives": tp + fn, "exist_acc": s["exist_correct"] / max(s["slots"], 1.0),
            "sdf_mae_mm": s["sdf_abs_mm_sum"] / max(s["objects"], 1.0)}

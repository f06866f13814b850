"""`mjxlab train configs/field_graph.yaml`: the three-model pipeline, staged or end to end.

Schedules (config `schedule`):

* `staged` (seed Section 7): phase1 (encoder + belief field, supervised) -> phase2 (vectorizer,
  InfoNCE, encoder frozen) -> phase3a (cross-encoder alignment, CLIP InfoNCE) -> phase3b (action
  head, behaviour cloning, alignment frozen). Each phase starts a fresh optimiser on the previous
  phase's parameters; frozen parts get `optax.set_to_zero` through `optax.multi_transform` and a
  stop-gradient (no backward pass through them).
* `end_to_end` (seed Section 10): e2e_warmup (L_sup + L_ctr, small lr) -> e2e_joint (L_sup +
  L_ctr + L_align + L_action, every model) -> e2e_refine (L_action, encoder and field frozen).
  One optimiser runs through the three; the phase decides (from the step) the loss weights, the
  learning rate and which models' updates are applied, so they share one compiled update. The
  action loss back-propagates through the cross-encoder, the vectorizer and the encoder.
  Its total number of optimiser steps (and scenes) equals the staged schedule's.
* `both`: staged, then end_to_end from the same initial parameters, in one run directory.

Every step draws fresh scenes (data.make_sampler: one jitted, vmapped labeller). The host loop
logs `<phase>/<metric>` rows (MetricsLogger; `update` = global step over all phases), evaluates
on a fixed held-out set at `eval_every` and at the end of each phase (`<phase>/eval/<metric>`),
checkpoints each phase in `checkpoints/<phase>/` (orbax) and records finished phases in
`phases.json`. `--resume` skips finished phases (restoring their final parameters) and continues
the current one from its last checkpoint. Plots: `plots/<phase>.png`, `plots/losses.png`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mjxlab.config import ConfigError
from mjxlab.run.checkpoint import Checkpointer
from mjxlab.run.rundir import MetricsLogger, RunDir

from . import cross_encoder as cross_lib
from . import data as data_lib
from . import demos as demos_lib
from . import encoder as enc_lib
from . import field as field_lib
from . import query_eval
from . import text as text_lib
from . import vectorizer as vec_lib

SCHEDULES = ("staged", "end_to_end", "both")
STAGED_PHASES = ("phase1", "phase2", "phase3a", "phase3b")
E2E_PHASES = ("e2e_warmup", "e2e_joint", "e2e_refine")
MODEL_KEYS = ("encoder", "field", "vectorizer", "cross")
PHASE_METRICS = {
    "phase1": ("pos_err_cm", "contact_f1", "exist_acc", "sdf_mae_mm"),
    "phase2": ("retrieval_acc", "hard_negative_acc", "probe_r2_mass", "probe_r2_friction"),
    "phase3a": ("text_retrieval_acc",),
    "phase3b": ("task_success", "bc_mse", "expert_success"),
}
EVAL_VIEWS = (0, 2)  # front and angle1: the two cameras of the held-out retrieval pairs


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PhaseConfig:
    steps: int = 1000
    lr: float = 3e-4
    log_every: int = 100
    eval_every: int = 0  # steps between held-out evaluations; 0 = only at the end of the phase
    checkpoint_every: int = 1000


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 32  # scenes per step (all phases: the scene sampler compiles once)
    seed: int = 0
    # PRNG implementation of every key in the job. Why rbg: XLA:CPU spends ~7 s compiling one
    # rank-4 threefry draw (a conv kernel init) and seconds per vmapped draw; rbg draws compile in
    # ~1 s, which is most of the difference between a 2-minute and a 6-minute CPU preset.
    prng_impl: str = "rbg"  # rbg | threefry2x32 | unsafe_rbg
    grad_clip: float = 1.0
    weight_decay: float = 1e-4
    phase1: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=50_000))
    phase2: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=100_000))
    phase3a: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=50_000))
    phase3b: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=100_000))


@dataclass(frozen=True)
class EndToEndConfig:
    """Seed Section 10. Steps: the staged total, split into warm-up / joint / refinement."""
    warmup_fraction: float = 0.1
    refine_fraction: float = 0.2
    warmup_lr: float = 3e-5
    lr: float = 3e-4
    refine_lr: float = 1e-4
    supervised_weight: float = 1.0
    contrastive_weight: float = 1.0
    align_weight: float = 1.0
    action_weight: float = 1.0
    log_every: int = 100
    eval_every: int = 0
    checkpoint_every: int = 1000


@dataclass(frozen=True)
class EvalConfig:
    scenes: int = 512  # held-out scenes (rounded up to whole batches)
    seed: int = 1_000_003  # its own PRNG stream: never a training scene
    # targets: the seed's (pose < 1 cm, contact F1 > 0.9, probe R^2 > 0.8); the retrieval and
    # task-success thresholds are ours (the seed names the metrics without a number)
    pos_err_cm: float = 1.0
    contact_f1: float = 0.9
    probe_r2: float = 0.8
    retrieval_acc: float = 0.9
    text_retrieval_acc: float = 0.9
    task_success: float = 0.8
    # the query API from predicted beliefs vs ground truth (query_eval.py), in `mjxlab eval`
    query_scenes: int = 64  # 0 = skip
    query_what_if: bool = True  # steps MJX twice per object: the slow part on a CPU


@dataclass(frozen=True)
class Config:
    task: str = "field_graph"
    schedule: str = "staged"  # staged | end_to_end | both
    scenes: data_lib.SceneDataConfig = dataclasses.field(default_factory=data_lib.SceneDataConfig)
    encoder: enc_lib.EncoderConfig = dataclasses.field(default_factory=enc_lib.EncoderConfig)
    encoder_loss: enc_lib.EncoderLossConfig = dataclasses.field(default_factory=enc_lib.EncoderLossConfig)
    field: field_lib.FieldConfig = dataclasses.field(default_factory=field_lib.FieldConfig)
    vectorizer: vec_lib.VectorizerConfig = dataclasses.field(default_factory=vec_lib.VectorizerConfig)
    cross: cross_lib.CrossEncoderConfig = dataclasses.field(default_factory=cross_lib.CrossEncoderConfig)
    reach: demos_lib.ReachConfig = dataclasses.field(default_factory=demos_lib.ReachConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    end_to_end: EndToEndConfig = dataclasses.field(default_factory=EndToEndConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)


PRNG_IMPLS = ("rbg", "threefry2x32", "unsafe_rbg")


def make_key(cfg: Config, seed: int) -> jax.Array:
    return jax.random.key(seed, impl=cfg.train.prng_impl)


def check(cfg: Config) -> None:
    if cfg.train.prng_impl not in PRNG_IMPLS:
        raise ConfigError(f"train.prng_impl={cfg.train.prng_impl!r}; use one of {', '.join(PRNG_IMPLS)}")
    if cfg.schedule not in SCHEDULES:
        raise ConfigError(f"schedule={cfg.schedule!r}; use one of {', '.join(SCHEDULES)}")
    if cfg.encoder.image_size != cfg.scenes.image_size:
        raise ConfigError(f"encoder.image_size ({cfg.encoder.image_size}) must equal scenes.image_size "
                          f"({cfg.scenes.image_size}): the encoder sees the images as rendered")
    if cfg.field.latent_dim not in (None, cfg.encoder.latent_dim):
        raise ConfigError(f"field.latent_dim={cfg.field.latent_dim} but encoder.latent_dim={cfg.encoder.latent_dim}: the "
                          "field reads the encoder's slot latents; drop field.latent_dim (it follows the encoder)")
    data_lib.check(cfg.scenes)
    enc_lib.check(cfg.encoder, cfg.scenes.max_objects)
    vec_lib.check(cfg.vectorizer)
    if cfg.train.batch_size < 2:
        raise ConfigError(f"train.batch_size={cfg.train.batch_size}: contrastive phases need >= 2 scenes per batch")
    if cfg.eval.scenes < 4:
        raise ConfigError(f"eval.scenes={cfg.eval.scenes}: the physics probe needs >= 4 held-out scenes")
    e = cfg.end_to_end
    if not (0 <= e.warmup_fraction and 0 <= e.refine_fraction and e.warmup_fraction + e.refine_fraction < 1):
        raise ConfigError("end_to_end.warmup_fraction and refine_fraction must be >= 0 with a sum < 1 "
                          f"(got {e.warmup_fraction} + {e.refine_fraction}): the joint phase needs steps")


def schedules(cfg: Config) -> tuple[str, ...]:
    return {"staged": ("staged",), "end_to_end": ("end_to_end",), "both": ("staged", "end_to_end")}[cfg.schedule]


def e2e_steps(cfg: Config) -> tuple[int, int, int]:
    """(warm-up, joint, refinement) steps: the staged total split by the configured fractions."""
    t = cfg.train
    total = t.phase1.steps + t.phase2.steps + t.phase3a.steps + t.phase3b.steps
    warm = int(round(total * cfg.end_to_end.warmup_fraction))
    refine = int(round(total * cfg.end_to_end.refine_fraction))
    return warm, total - warm - refine, refine


# ----------------------------------------------------------------------------- models


class Models(NamedTuple):
    encoder: enc_lib.Encoder
    field: field_lib.BeliefField
    vectorizer: vec_lib.StateVectorizer
    cross: cross_lib.CrossEncoder


def build_models(cfg: Config) -> Models:
    belief = cfg.field.build(default_latent_dim=cfg.encoder.latent_dim)
    text_len = max(text_lib.description_length(cfg.scenes.max_objects), text_lib.INSTRUCTION_LENGTH)
    return Models(enc_lib.Encoder(cfg.encoder), belief, vec_lib.StateVectorizer(cfg.vectorizer),
                  cross_lib.CrossEncoder(cfg.cross, text_len))


def init_params(cfg: Config, key: jax.Array) -> dict:
    """Variables of all four models: {"encoder": {"params": ...}, "field": ..., ...}."""
    return _init_program(cfg)(*jax.random.split(key, 4))


@functools.lru_cache(maxsize=8)
def _init_program(cfg: Config):
    """The jitted initialiser, one per config (so repeated calls, e.g. a template for restoring
    a checkpoint or the tests, do not compile again)."""
    models = build_models(cfg)
    S, E = cfg.encoder.n_slots, cfg.encoder.edge_dim
    size = cfg.scenes.image_size

    def init(k_enc, k_field, k_vec, k_cross):
        image = jnp.zeros((1, size, size, 3))
        vec_in = dict(z=jnp.zeros((1, S, cfg.encoder.latent_dim)), pose=jnp.zeros((1, S, 7)), existence=jnp.ones((1, S)),
                      edge_features=jnp.zeros((1, S, S, E)), contact_prob=jnp.zeros((1, S, S)),
                      physics=jnp.zeros((1, S, vec_lib.PHYSICS_DIM)))
        tokens = jnp.zeros((1, models.cross.max_text_length), jnp.int32)
        return {"encoder": models.encoder.init(k_enc, image),
                "field": field_lib.init_field(models.field, k_field),
                "vectorizer": models.vectorizer.init(k_vec, **vec_in),
                "cross": models.cross.init(k_cross, jnp.zeros((1, cfg.vectorizer.output_dim)), tokens, image, jnp.zeros((1, 3)))}

    # runs once: a quickly compiled program beats a fast one (XLA's O0 halves its CPU compile time)
    return jax.jit(init, compiler_options={"xla_backend_optimization_level": 0})


def param_count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def field_apply(models: Models) -> field_lib.FieldApply:
    return lambda variables, x, d, t, z: models.field.apply(variables, x, d, t, z)


# ----------------------------------------------------------------------------- pipeline pieces


def pick_views(batch: data_lib.SceneBatch, view: jax.Array) -> jax.Array:
    """[B] view index -> images [B, H, W, 3]."""
    return batch.rgb[jnp.arange(view.shape[0]), view]


def encode(models: Models, params: dict, images: jax.Array) -> dict:
    return models.encoder.apply(params["encoder"], images)


def matched_slots(cfg: Config, enc_out: dict, objects) -> jax.Array:
    """[B, S]: slot of each padded ground-truth column, per scene."""
    return jax.vmap(lambda o, g: enc_lib.match(o, g, cfg.encoder, cfg.encoder_loss))(enc_out, objects)


def slot_physics(cfg: Config, slot_of, objects, key) -> jax.Array:
    """Measured material beliefs (ground truth + noise) on the matched slots [B, S, 2] (see the
    vectorizer docstring). slot_of [B, S]; objects batched like it (any leading axes flatten)."""
    physics = data_lib.physics_features(objects)  # [..., N, 2]
    noise = jax.random.normal(key, (physics.size,)).reshape(physics.shape)  # one flat draw: cheap to compile
    noisy = physics + cfg.vectorizer.physics_noise * noise
    return jax.vmap(vec_lib.slot_physics)(slot_of, noisy, objects.exists)


def vectorize(models: Models, cfg: Config, params: dict, enc_out: dict, physics: jax.Array) -> jax.Array:
    return models.vectorizer.apply(params["vectorizer"], **vec_lib.node_inputs(enc_out, cfg.encoder.position_unit),
                                   physics=physics)


def _concat(*trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def _split(tree, n: int):
    return [jax.tree.map(lambda x: x[i * (x.shape[0] // n):(i + 1) * (x.shape[0] // n)], tree) for i in range(n)]


def contrastive_vectors(models, cfg, params, batch, out_a, out_b, slot_a, slot_b, key):
    """Scene vectors of views a and b and of their material-swapped hard negatives."""
    k_swap, k_noise = jax.random.split(key)
    swapped = data_lib.swap_materials(k_swap, batch.objects)
    objects = _concat(batch.objects, batch.objects, swapped, swapped)
    physics = slot_physics(cfg, jnp.concatenate([slot_a, slot_b, slot_a, slot_b]), objects, k_noise)
    s = vectorize(models, cfg, params, _concat(out_a, out_b, out_a, out_b), physics)
    return _split(s, 4)  # s_a, s_b, hard_a, hard_b


def contrastive_loss(cfg: Config, s_a, s_b, hard_a, hard_b) -> jax.Array:
    if not cfg.vectorizer.hard_negatives:
        hard_a = hard_b = None
    return vec_lib.symmetric_info_nce(s_a, s_b, cfg.vectorizer.temperature, hard_a, hard_b)


def two_views(key: jax.Array, batch_size: int, n_views: int) -> tuple[jax.Array, jax.Array]:
    k_a, k_b = jax.random.split(key)
    a = jax.random.randint(k_a, (batch_size,), 0, n_views)
    return a, (a + jax.random.randint(k_b, (batch_size,), 1, n_views)) % n_views


def encoder_loss(models, cfg, params, batch, out, slot_of, view, key) -> tuple[jax.Array, dict]:
    keys = jax.random.split(key, view.shape[0])
    apply = field_apply(models)
    total, terms = jax.vmap(lambda o, m, s, v, k: enc_lib.scene_losses(o, m, s, v, apply, params["field"], k, cfg.encoder,
                                                                        cfg.encoder_loss))(out, slot_of, batch, view, keys)
    return jnp.mean(total), jax.tree.map(jnp.mean, terms)


def cross_embeddings(models, params, s, tokens, images) -> tuple[jax.Array, jax.Array, jax.Array]:
    cross = models.cross
    p = params["cross"]
    return (cross.apply(p, s, method=cross_lib.CrossEncoder.encode_scene),
            cross.apply(p, tokens, method=cross_lib.CrossEncoder.encode_text),
            cross.apply(p, images, method=cross_lib.CrossEncoder.encode_image))


def predict_actions(models, params, scene_emb, text_emb, image_emb, pusher) -> jax.Array:
    """Embeddings [B, E], pusher states [B, T, 3] -> actions [B, T, 6]."""
    B, T = pusher.shape[:2]
    rep = lambda x: jnp.repeat(x, T, axis=0)  # noqa: E731
    action, _ = models.cross.apply(params["cross"], rep(scene_emb), rep(text_emb), rep(image_emb), pusher.reshape(B * T, 3),
                                   method=cross_lib.CrossEncoder.act)
    return action.reshape(B, T, -1)


def temperature(models, params):
    return models.cross.apply(params["cross"], method=cross_lib.CrossEncoder.temperature)


def reach_batch(cfg: Config, key, objects) -> dict:
    episodes = jax.vmap(lambda k, o: demos_lib.sample_episode(cfg.reach, k, o))(jax.random.split(key, objects.shape.shape[0]), objects)
    episodes["tokens"] = text_lib.instruction(episodes["instruction"])
    return episodes


def freeze(params: dict, trainable: tuple[str, ...]) -> dict:
    """Stop gradients into the models that do not train (no backward pass through them)."""
    return {k: (v if k in trainable else jax.lax.stop_gradient(v)) for k, v in params.items()}


# ----------------------------------------------------------------------------- phase losses


def phase1_loss(models, cfg, params, batch, key):
    params = freeze(params, ("encoder", "field"))
    k_view, k_loss = jax.random.split(key)
    view = jax.random.randint(k_view, (batch.rgb.shape[0],), 0, batch.rgb.shape[1])
    out = encode(models, params, pick_views(batch, view))
    return encoder_loss(models, cfg, params, batch, out, matched_slots(cfg, out, batch.objects), view, k_loss)


def phase2_loss(models, cfg, params, batch, key):
    params = freeze(params, ("vectorizer",))
    k_view, k_vec = jax.random.split(key)
    B = batch.rgb.shape[0]
    a, b = two_views(k_view, B, batch.rgb.shape[1])
    out = encode(models, params, jnp.concatenate([pick_views(batch, a), pick_views(batch, b)]))
    (out_a, out_b), (slot_a, slot_b) = _split(out, 2), _split(matched_slots(cfg, out, _concat(batch.objects, batch.objects)), 2)
    s_a, s_b, hard_a, hard_b = contrastive_vectors(models, cfg, params, batch, out_a, out_b, slot_a, slot_b, k_vec)
    loss = contrastive_loss(cfg, s_a, s_b, hard_a, hard_b)
    cosine = vec_lib.normalize(s_a) @ vec_lib.normalize(s_b).T
    return loss, {"retrieval_acc_batch": jnp.mean(jnp.argmax(cosine, 1) == jnp.arange(B))}


def _scene_vector_one_view(models, cfg, params, batch, key):
    k_view, k_phys = jax.random.split(key)
    view = jax.random.randint(k_view, (batch.rgb.shape[0],), 0, batch.rgb.shape[1])
    images = pick_views(batch, view)
    out = encode(models, params, images)
    physics = slot_physics(cfg, matched_slots(cfg, out, batch.objects), batch.objects, k_phys)
    return vectorize(models, cfg, params, out, physics), images


def phase3a_loss(models, cfg, params, batch, key):
    params = freeze(params, ("cross",))
    s, images = _scene_vector_one_view(models, cfg, params, batch, key)
    tokens = jax.vmap(text_lib.describe)(batch.objects)
    se, te, ie = cross_embeddings(models, params, s, tokens, images)
    loss, terms = cross_lib.alignment_loss(se, te, ie, temperature(models, params), cfg.cross.image_weight)
    return loss, {**terms, "temperature": temperature(models, params)}


def phase3b_loss(models, cfg, params, batch, key):
    params = freeze(params, ("cross",))
    k_s, k_demo = jax.random.split(key)
    s, images = _scene_vector_one_view(models, cfg, params, batch, k_s)
    demo = reach_batch(cfg, k_demo, batch.objects)
    se, te, ie = jax.lax.stop_gradient(cross_embeddings(models, params, s, demo["tokens"], images))  # aligned, frozen
    pred = predict_actions(models, params, se, te, ie, demo["pusher"])
    return cross_lib.action_loss(pred, demo["action"]), {}


def e2e_loss(models, cfg, params, batch, key, weights):
    """All four losses with gradients through every model; `weights` (traced) pick the phase."""
    k_view, k_sup, k_vec, k_demo = jax.random.split(key, 4)
    B = batch.rgb.shape[0]
    a, b = two_views(k_view, B, batch.rgb.shape[1])
    images_a = pick_views(batch, a)
    out = encode(models, params, jnp.concatenate([images_a, pick_views(batch, b)]))
    both = _concat(batch, batch)
    slot_of = matched_slots(cfg, out, both.objects)
    (out_a, out_b), (slot_a, slot_b) = _split(out, 2), _split(slot_of, 2)
    sup, sup_terms = encoder_loss(models, cfg, params, both, out, slot_of, jnp.concatenate([a, b]), k_sup)
    s_a, s_b, hard_a, hard_b = contrastive_vectors(models, cfg, params, batch, out_a, out_b, slot_a, slot_b, k_vec)
    ctr = contrastive_loss(cfg, s_a, s_b, hard_a, hard_b)
    tokens = jax.vmap(text_lib.describe)(batch.objects)
    se, te, ie = cross_embeddings(models, params, s_a, tokens, images_a)
    align, _ = cross_lib.alignment_loss(se, te, ie, temperature(models, params), cfg.cross.image_weight)
    demo = reach_batch(cfg, k_demo, batch.objects)
    te_ins = models.cross.apply(params["cross"], demo["tokens"], method=cross_lib.CrossEncoder.encode_text)
    act = cross_lib.action_loss(predict_actions(models, params, se, te_ins, ie, demo["pusher"]), demo["action"])
    total = weights["sup"] * sup + weights["ctr"] * ctr + weights["align"] * align + weights["action"] * act
    return total, {"supervised": sup, "contrastive": ctr, "align": align, "action": act,
                   **{f"sup_{k}": v for k, v in sup_terms.items()}}


STAGED_LOSSES = {"phase1": phase1_loss, "phase2": phase2_loss, "phase3a": phase3a_loss, "phase3b": phase3b_loss}


def staged_trainable(phase: str) -> Callable[[tuple], bool]:
    """Which parameters a staged phase updates, by their path in the params tree."""
    def trainable(path) -> bool:
        model = path[0].key
        if phase == "phase1":
            return model in ("encoder", "field")
        if phase == "phase2":
            return model == "vectorizer"
        if model != "cross":
            return False
        in_action = len(path) > 2 and getattr(path[2], "key", None) in cross_lib.ACTION_PARTS
        return in_action if phase == "phase3b" else not in_action
    return trainable


# ----------------------------------------------------------------------------- learners / updates


@struct.dataclass
class Learner:
    params: dict
    opt_state: optax.OptState
    step: jax.Array  # optimiser steps in this learner's schedule segment
    rng: jax.Array  # raw key data (uint32), so checkpoints hold plain arrays; see next_key


def next_key(cfg: Config, learner: Learner) -> tuple[jax.Array, jax.Array]:
    """(new raw rng for the learner, a typed key for this step)."""
    rng, key = jax.random.split(jax.random.wrap_key_data(learner.rng, impl=cfg.train.prng_impl))
    return jax.random.key_data(rng), key


def new_learner(cfg: Config, params: dict, tx: optax.GradientTransformation, key: jax.Array) -> Learner:
    return Learner(params, tx.init(params), jnp.zeros((), jnp.int32), jax.random.key_data(key))


def staged_optimizer(cfg: Config, phase: str) -> optax.GradientTransformation:
    pc: PhaseConfig = getattr(cfg.train, phase)
    trainable = staged_trainable(phase)
    labels = lambda params: jax.tree_util.tree_map_with_path(lambda p, _: "train" if trainable(p) else "frozen", params)  # noqa: E731
    return optax.chain(optax.clip_by_global_norm(cfg.train.grad_clip),
                       optax.multi_transform({"train": optax.adamw(pc.lr, weight_decay=cfg.train.weight_decay),
                                              "frozen": optax.set_to_zero()}, labels))


def e2e_segment(cfg: Config, step: jax.Array) -> jax.Array:
    warm, joint, _ = e2e_steps(cfg)
    return (step >= warm).astype(jnp.int32) + (step >= warm + joint).astype(jnp.int32)


def e2e_optimizer(cfg: Config) -> optax.GradientTransformation:
    e = cfg.end_to_end
    lr = lambda count: jnp.array([e.warmup_lr, e.lr, e.refine_lr])[e2e_segment(cfg, count)]  # noqa: E731
    return optax.chain(optax.clip_by_global_norm(cfg.train.grad_clip), optax.adamw(lr, weight_decay=cfg.train.weight_decay))


def e2e_weights(cfg: Config, segment: jax.Array) -> tuple[dict, dict]:
    """Loss weights and per-model update masks of the warm-up / joint / refinement segment."""
    e = cfg.end_to_end
    table = {"sup": (e.supervised_weight, e.supervised_weight, 0.0), "ctr": (e.contrastive_weight, e.contrastive_weight, 0.0),
             "align": (0.0, e.align_weight, 0.0), "action": (0.0, e.action_weight, e.action_weight)}
    masks = {"encoder": (1.0, 1.0, 0.0), "field": (1.0, 1.0, 0.0), "vectorizer": (1.0, 1.0, 1.0), "cross": (0.0, 1.0, 1.0)}
    pick = lambda v: jnp.array(v)[segment]  # noqa: E731
    return {k: pick(v) for k, v in table.items()}, {k: pick(v) for k, v in masks.items()}


@functools.lru_cache(maxsize=16)
def staged_program(cfg: Config, phase: str) -> tuple[optax.GradientTransformation, Callable]:
    """(optimiser, jitted update) of a staged phase, one per config: the tests and an in-process
    `mjxlab train` of the same config share one compilation."""
    tx = staged_optimizer(cfg, phase)
    return tx, make_staged_update(build_models(cfg), cfg, phase, tx)


@functools.lru_cache(maxsize=4)
def e2e_program(cfg: Config) -> tuple[optax.GradientTransformation, Callable]:
    tx = e2e_optimizer(cfg)
    return tx, make_e2e_update(build_models(cfg), cfg, tx)


def make_staged_update(models: Models, cfg: Config, phase: str, tx: optax.GradientTransformation):
    loss_fn = STAGED_LOSSES[phase]

    @jax.jit
    def update(learner: Learner, batch: data_lib.SceneBatch):
        rng, key = next_key(cfg, learner)
        (loss, metrics), grads = jax.value_and_grad(lambda p: loss_fn(models, cfg, p, batch, key), has_aux=True)(learner.params)
        updates, opt_state = tx.update(grads, learner.opt_state, learner.params)
        params = optax.apply_updates(learner.params, updates)
        return learner.replace(params=params, opt_state=opt_state, step=learner.step + 1, rng=rng), {"loss": loss, **metrics}

    return update


def make_e2e_update(models: Models, cfg: Config, tx: optax.GradientTransformation):
    @jax.jit
    def update(learner: Learner, batch: data_lib.SceneBatch):
        rng, key = next_key(cfg, learner)
        weights, masks = e2e_weights(cfg, e2e_segment(cfg, learner.step))
        (loss, metrics), grads = jax.value_and_grad(lambda p: e2e_loss(models, cfg, p, batch, key, weights), has_aux=True)(learner.params)
        updates, opt_state = tx.update(grads, learner.opt_state, learner.params)
        updates = {k: jax.tree.map(lambda u: u * masks[k], v) for k, v in updates.items()}  # frozen models stay put
        params = optax.apply_updates(learner.params, updates)
        return learner.replace(params=params, opt_state=opt_state, step=learner.step + 1, rng=rng), {"loss": loss, **metrics}

    return update


# ----------------------------------------------------------------------------- evaluation


@functools.lru_cache(maxsize=4)
def make_slot_reader(cfg: Config):
    """(params, image [H, W, 3], objects) -> what the encoder believes about each object of one
    scene: the Hungarian-matched slot's existence probability, position, unit quaternion, latent
    z and the contact probabilities between matched slots (jitted; query_eval.py reads it)."""
    models = build_models(cfg)

    def read(params, image, objects):
        out = encode(models, params, image[None])
        slot_of = matched_slots(cfg, out, jax.tree.map(lambda x: x[None], objects))[0, :objects.pos.shape[0]]
        out = jax.tree.map(lambda x: x[0], out)
        quat = out["quat"][slot_of]
        return {"exist_prob": jax.nn.sigmoid(out["exist_logit"][slot_of]), "pos": out["pos"][slot_of],
                "quat": quat / jnp.linalg.norm(quat, axis=-1, keepdims=True), "z": out["z"][slot_of],
                "contact_prob": jax.nn.sigmoid(out["contact_logit"][slot_of[:, None], slot_of[None, :]])}

    return jax.jit(read)


def make_eval_chunk(cfg: Config):
    """One jitted program computing every metric's raw material on a chunk of held-out scenes:
    (params, SceneBatch of train.batch_size scenes, key) -> dict. Cached per config; `eval.*`
    never reaches the program, so evaluations with other options share it."""
    return _eval_program(dataclasses.replace(cfg, eval=EvalConfig()))


@functools.lru_cache(maxsize=4)
def _eval_program(cfg: Config):
    models = build_models(cfg)
    apply = field_apply(models)

    def chunk(params: dict, batch: data_lib.SceneBatch, key: jax.Array) -> dict:
        B, V = batch.rgb.shape[:2]
        k_metric, k_vec, k_phys, k_ins, k_start, k_demo = jax.random.split(key, 6)
        out = encode(models, params, batch.rgb.reshape(B * V, *batch.rgb.shape[2:]))
        scenes_v = jax.tree.map(lambda x: jnp.repeat(x, V, axis=0), batch)
        slot_of = matched_slots(cfg, out, scenes_v.objects)
        sums = jax.vmap(lambda o, m, s, k: enc_lib.scene_metrics(o, m, s, apply, params["field"], k, cfg.encoder, cfg.encoder_loss))(
            out, slot_of, scenes_v, jax.random.split(k_metric, B * V))
        view_of = lambda tree, v: jax.tree.map(lambda x: x.reshape(B, V, *x.shape[1:])[:, v], tree)  # noqa: E731
        out_a, out_b = view_of(out, EVAL_VIEWS[0]), view_of(out, EVAL_VIEWS[1])
        s_a, s_b, _, hard_b = contrastive_vectors(models, cfg, params, batch, out_a, out_b, view_of(slot_of, EVAL_VIEWS[0]),
                                                  view_of(slot_of, EVAL_VIEWS[1]), k_vec)
        images = batch.rgb[:, EVAL_VIEWS[0]]
        se, te, ie = cross_embeddings(models, params, s_a, jax.vmap(text_lib.describe)(batch.objects), images)

        instruction = jax.random.randint(k_ins, (B,), 0, len(text_lib.INSTRUCTIONS))
        te_ins = models.cross.apply(params["cross"], text_lib.instruction(instruction), method=cross_lib.CrossEncoder.encode_text)
        starts = jax.vmap(lambda k: demos_lib.sample_start(cfg.reach, k))(jax.random.split(k_start, B))

        def policy_rollout(se, te, ie, obj, ins, start):
            def policy(p):
                action, _ = models.cross.apply(params["cross"], se[None], te[None], ie[None], p[None], method=cross_lib.CrossEncoder.act)
                return action[0]
            return demos_lib.rollout(cfg.reach, policy, obj, ins, start)

        def expert_rollout(obj, ins, start):
            target = demos_lib.target_point(obj, demos_lib.target_slot(obj, ins))
            return demos_lib.rollout(cfg.reach, lambda p: demos_lib.expert_action(cfg.reach, p, target), obj, ins, start)

        policy = jax.vmap(policy_rollout)(se, te_ins, ie, batch.objects, instruction, starts)
        expert = jax.vmap(expert_rollout)(batch.objects, instruction, starts)
        demo = reach_batch(cfg, k_demo, batch.objects)
        te_demo = models.cross.apply(params["cross"], demo["tokens"], method=cross_lib.CrossEncoder.encode_text)
        bc_err = jnp.mean((predict_actions(models, params, se, te_demo, ie, demo["pusher"]) - demo["action"]) ** 2, (1, 2))
        return {"sums": jax.tree.map(jnp.sum, sums), "s_a": s_a, "s_b": s_b, "hard_b": hard_b,
                "probe_targets": jax.vmap(data_lib.probe_targets)(batch.objects), "scene_emb": se, "text_emb": te,
                "success": policy["success"], "distance": policy["distance"], "expert_success": expert["success"],
                "bc_mse": bc_err}

    return jax.jit(chunk)


def summarize_eval(cfg: Config, chunks: list[dict]) -> dict:
    """Host side: the metric suite from the chunks' raw outputs."""
    cat = lambda k: np.concatenate([np.asarray(c[k]) for c in chunks])  # noqa: E731
    sums = {k: sum(float(c["sums"][k]) for c in chunks) for k in chunks[0]["sums"]}
    m = enc_lib.summarize_metrics(sums)
    s_a, s_b = cat("s_a"), cat("s_b")
    r2 = vec_lib.ridge_probe_r2(s_a, cat("probe_targets"), cfg.vectorizer.probe_ridge)
    m.update({"retrieval_acc": vec_lib.retrieval_accuracy(s_a, s_b),
              "hard_negative_acc": vec_lib.hard_negative_accuracy(s_a, s_b, cat("hard_b")),
              "probe_r2_mass": float(r2[0]), "probe_r2_friction": float(r2[1]),
              "text_retrieval_acc": vec_lib.retrieval_accuracy(cat("text_emb"), cat("scene_emb")),
              "task_success": float(cat("success").mean()), "reach_distance_cm": float(100 * cat("distance").mean()),
              "expert_success": float(cat("expert_success").mean()), "bc_mse": float(cat("bc_mse").mean()),
              "eval_scenes": int(len(s_a))})
    return m


class Evaluator:
    """A fixed held-out scene set and the compiled evaluation program."""

    def __init__(self, cfg: Config, n_scenes: int | None = None):
        bs = cfg.train.batch_size
        n = n_scenes or cfg.eval.scenes
        key = make_key(cfg, cfg.eval.seed)
        self.batches = [data_lib.make_sampler(cfg.scenes, bs)(k) for k in jax.random.split(key, -(-n // bs))]
        self.keys = jax.random.split(jax.random.fold_in(key, 1), len(self.batches))
        self.chunk = make_eval_chunk(cfg)
        self.cfg = cfg

    def __call__(self, params: dict) -> dict:
        return summarize_eval(self.cfg, [self.chunk(params, b, k) for b, k in zip(self.batches, self.keys)])


def targets_report(cfg: Config, metrics: dict) -> dict:
    """The phase targets: value, threshold, reached."""
    e = cfg.eval
    rows = {"phase1/pos_err_cm": (metrics["pos_err_cm"], "<", e.pos_err_cm),
            "phase1/contact_f1": (metrics["contact_f1"], ">", e.contact_f1),
            "phase2/probe_r2_mass": (metrics["probe_r2_mass"], ">", e.probe_r2),
            "phase2/probe_r2_friction": (metrics["probe_r2_friction"], ">", e.probe_r2),
            "phase2/retrieval_acc": (metrics["retrieval_acc"], ">", e.retrieval_acc),
            "phase3a/text_retrieval_acc": (metrics["text_retrieval_acc"], ">", e.text_retrieval_acc),
            "phase3b/task_success": (metrics["task_success"], ">", e.task_success)}
    return {k: {"value": v, "target": f"{op} {t}", "reached": bool(v < t if op == "<" else v > t)} for k, (v, op, t) in rows.items()}


# ----------------------------------------------------------------------------- host loop


class PhaseLog:
    """phases.json: which phases finished, at which step, with which held-out metrics."""

    def __init__(self, run: RunDir):
        self.path = run.path / "phases.json"
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {"done": {}}

    def done(self, phase: str) -> bool:
        return phase in self.data["done"]

    def mark(self, phase: str, info: dict) -> None:
        self.data["done"][phase] = info
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        tmp.replace(self.path)


@dataclass
class PhaseSpec:
    name: str
    start: int  # this learner's step at which the phase begins
    end: int  # ... and ends
    offset: int  # global step of the phase's first step (for logs / data keys)
    log_every: int
    eval_every: int
    checkpoint_every: int


def phase_specs(cfg: Config, schedule: str) -> list[PhaseSpec]:
    specs, offset = [], 0
    if schedule == "staged":
        for name in STAGED_PHASES:
            pc: PhaseConfig = getattr(cfg.train, name)
            specs.append(PhaseSpec(name, 0, pc.steps, offset, pc.log_every, pc.eval_every, pc.checkpoint_every))
            offset += pc.steps
    else:
        e, start = cfg.end_to_end, 0
        for name, n in zip(E2E_PHASES, e2e_steps(cfg)):
            specs.append(PhaseSpec(name, start, start + n, start, e.log_every, e.eval_every, e.checkpoint_every))
            start += n
    return specs


def run_phase(spec: PhaseSpec, learner: Learner, update, sample, evaluator: Evaluator, run: RunDir,
              logger: MetricsLogger, data_key: jax.Array, global_base: int) -> tuple[Learner, dict]:
    """Train one phase from `learner.step` to `spec.end`; returns the learner and its final eval."""
    ckpt = Checkpointer(run.checkpoints / spec.name)
    relevant = PHASE_METRICS.get(spec.name)
    step = int(learner.step)  # counted on the host from here: reading it back would wait for every update
    t0, first = None, step  # the rate clock starts after the first (compiling) step
    acc: list[dict] = []

    def log_eval(step: int) -> dict:
        metrics = evaluator(learner.params)
        shown = {k: metrics[k] for k in relevant} if relevant else metrics
        logger.log(global_base + step, {"update": global_base + step, "phase": spec.name,
                                        **{f"{spec.name}/eval/{k}": v for k, v in shown.items()}})
        print(f"  [{spec.name}] eval @ {step - spec.start}: " + "  ".join(f"{k} {v:.4g}" for k, v in shown.items()))
        return metrics

    try:
        while step < spec.end:
            batch = sample(jax.random.fold_in(data_key, global_base + step))
            learner, metrics = update(learner, batch)
            acc.append(metrics)
            step += 1
            if t0 is None:
                jax.block_until_ready(metrics)
                t0, first = time.time(), step
            local = step - spec.start
            if local % spec.log_every == 0 or step == spec.end:
                mean = {k: float(np.mean([float(m[k]) for m in acc])) for k in acc[0]}
                acc = []
                rate = (step - first) / max(time.time() - t0, 1e-9) if step > first else float("nan")
                logger.log(global_base + step, {"update": global_base + step, "phase": spec.name, f"{spec.name}/step": local,
                                                f"{spec.name}/steps_per_s": rate, **{f"{spec.name}/{k}": v for k, v in mean.items()}})
                print(f"  [{spec.name}] step {local}/{spec.end - spec.start}: loss {mean['loss']:.4f} ({rate:.1f} steps/s)")
            if spec.eval_every and local % spec.eval_every == 0 and step < spec.end:
                log_eval(step)
            if local % spec.checkpoint_every == 0 and step < spec.end:
                ckpt.save(step, learner, {"phase": spec.name, "step": step})
        final = log_eval(int(learner.step))
        if ckpt.latest_step() != int(learner.step):  # a resumed, already finished phase has it
            ckpt.save(int(learner.step), learner, {"phase": spec.name, "step": int(learner.step), "done": True})
    finally:
        ckpt.close()
    return learner, final


def restore(run: RunDir, phase: str, template: Learner) -> Learner | None:
    ckpt = Checkpointer(run.checkpoints / phase)
    try:
        if ckpt.latest_step() is None:
            return None
        learner, _ = ckpt.restore(template)
        return jax.tree.map(jnp.asarray, learner)
    finally:
        ckpt.close()


def train_schedule(cfg: Config, schedule: str, init: dict, run: RunDir, log: PhaseLog,
                   logger: MetricsLogger, evaluator: Evaluator, resume: bool, global_base: int) -> tuple[dict, dict]:
    """Run (or resume) every phase of one schedule. Returns (final params, {phase: eval metrics})."""
    sample = data_lib.make_sampler(cfg.scenes, cfg.train.batch_size)
    data_key = jax.random.fold_in(make_key(cfg, cfg.train.seed), 7)
    rng = jax.random.fold_in(make_key(cfg, cfg.train.seed), 11)
    params, results = init, {}
    specs = phase_specs(cfg, schedule)
    learner = None
    if schedule == "end_to_end":
        tx, update = e2e_program(cfg)
        learner = new_learner(cfg, params, tx, rng)
    for spec in specs:
        if schedule == "staged":
            tx, update = staged_program(cfg, spec.name)
            learner = new_learner(cfg, params, tx, jax.random.fold_in(rng, spec.offset))
        restored = restore(run, spec.name, learner) if resume else None
        if log.done(spec.name):
            if restored is None:
                raise FileNotFoundError(f"phases.json marks {spec.name} done but checkpoints/{spec.name} is empty; "
                                        f"delete {spec.name} from {log.path} to retrain it")
            learner, results[spec.name] = restored, log.data["done"][spec.name]["metrics"]
            print(f"[{spec.name}] done before: skipped")
            params = learner.params
            continue
        if restored is not None:
            learner = restored
            run.truncate_metrics(global_base + spec.offset + int(learner.step) - spec.start)
            print(f"[{spec.name}] resumed at step {int(learner.step) - spec.start}")
        print(f"[{spec.name}] {spec.end - spec.start} steps")
        t0 = time.time()
        learner, metrics = run_phase(spec, learner, update, sample, evaluator, run, logger, data_key,
                                     global_base + spec.offset - spec.start)
        results[spec.name] = metrics
        log.mark(spec.name, {"step": int(learner.step), "seconds": time.time() - t0, "metrics": metrics})
        params = learner.params
    return params, results


def train(cfg: Config, run: RunDir, resume: bool = False) -> dict:
    check(cfg)
    t0 = time.time()
    init = init_params(cfg, make_key(cfg, cfg.train.seed))
    counts = {k: param_count(init[k]) for k in MODEL_KEYS}
    print("parameters: " + ", ".join(f"{k} {v / 1e6:.3f}M" for k, v in counts.items()))
    log = PhaseLog(run)
    evaluator = None
    logger = MetricsLogger(run)
    summary: dict[str, Any] = {"schedule": cfg.schedule, "parameters": counts}
    try:
        base = 0
        for schedule in schedules(cfg):
            specs = phase_specs(cfg, schedule)
            if evaluator is None and not all(log.done(s.name) for s in specs):
                evaluator = Evaluator(cfg)
            _, results = train_schedule(cfg, schedule, init, run, log, logger, evaluator, resume, base)
            summary[schedule] = {"phases": results, "final": results[specs[-1].name]}
            summary["final_eval"] = {f"{schedule}/{k}": v for k, v in results[specs[-1].name].items()} | summary.get("final_eval", {})
            base += max(s.offset + s.end - s.start for s in specs)
    finally:
        logger.close()
    plot_phases(run)
    summary["train_seconds"] = time.time() - t0
    (run.path / "final_metrics.json").write_text(json.dumps({k: summary[k] for k in schedules(cfg)}, indent=1))
    return summary


# ----------------------------------------------------------------------------- evaluate / plots


def load_final_params(run: RunDir, cfg: Config, schedule: str) -> dict:
    init = init_params(cfg, make_key(cfg, cfg.train.seed))
    last = phase_specs(cfg, schedule)[-1].name
    tx = staged_optimizer(cfg, last) if schedule == "staged" else e2e_optimizer(cfg)
    template = new_learner(cfg, init, tx, make_key(cfg, 0))
    learner = restore(run, last, template)
    if learner is None or not PhaseLog(run).done(last):
        raise FileNotFoundError(f"{run.path}: the {schedule} schedule has not finished (no completed {last}); "
                                f"finish it with `mjxlab train --resume {run.path}`")
    return learner.params


EVAL_OPTION_KEYS = tuple(f.name for f in dataclasses.fields(EvalConfig))


def evaluate(run: RunDir, **options) -> dict:
    """Held-out metrics of the finished schedule(s), the phase targets reached and the query
    API's accuracy from predicted beliefs (query_eval.py), written to <run>/eval/targets.json.
    Options override `eval.*` keys (e.g. scenes=256); the CLI's generic
    `seeds` option is the number of held-out scenes; `track` and `video` do not apply here."""
    cfg: Config = run.load_config()
    opts = {k: v for k, v in options.items() if v is not None and k != "video"}
    if "track" in opts:
        raise ConfigError("field_graph has no tracks: drop --track")
    if "seeds" in opts:
        opts["scenes"] = opts.pop("seeds")
    unknown = sorted(set(opts) - set(EVAL_OPTION_KEYS))
    if unknown:
        raise ConfigError(f"unknown evaluation option(s) {', '.join(unknown)}; valid: {', '.join(EVAL_OPTION_KEYS)}")
    cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, **opts))
    evaluator = Evaluator(cfg)
    result, query_rows = {}, {}
    for schedule in schedules(cfg):
        params = load_final_params(run, cfg, schedule)
        metrics = evaluator(params)
        result[schedule] = {"metrics": metrics, "targets": targets_report(cfg, metrics)}
        if cfg.eval.query_scenes > 0:
            queries = query_eval.evaluate(cfg, params, make_slot_reader(cfg), build_models(cfg).field, cfg.eval.query_scenes,
                                          cfg.eval.seed, cfg.eval.query_what_if)
            query_rows[schedule] = queries.pop("rows")
            result[schedule]["queries"] = queries
    run.eval.mkdir(exist_ok=True)
    (run.eval / "targets.json").write_text(json.dumps(result, indent=2))
    if query_rows:  # every answer pair, for a closer look
        (run.eval / "query_rows.json").write_text(json.dumps(query_rows, indent=1, default=str))
    return result


def plot_phases(run: RunDir) -> list[Path]:
    """plots/<phase>.png (training terms and held-out metrics) and plots/losses.png (all phases)."""
    from mjxlab.run.plots import subplots

    rows = run.read_metrics()
    phases = list(dict.fromkeys(r["phase"] for r in rows if "phase" in r))
    paths = []
    run.plots.mkdir(exist_ok=True)
    for phase in phases:
        mine = [r for r in rows if r.get("phase") == phase]
        train_keys = sorted({k for r in mine for k in r if k.startswith(f"{phase}/") and "/eval/" not in k
                             and not k.endswith(("/step", "/steps_per_s"))})
        eval_keys = sorted({k for r in mine for k in r if k.startswith(f"{phase}/eval/")})
        fig, axes = subplots(1, 2, figsize=(12, 4))
        for ax, keys, title in ((axes[0], train_keys, "training"), (axes[1], eval_keys, "held-out")):
            for key in keys:
                pts = [(r["update"], r[key]) for r in mine if isinstance(r.get(key), (int, float))]
                if pts:
                    x, y = zip(*pts)
                    ax.plot(x, y, marker="." if len(x) < 20 else None, label=key.split("/")[-1])
            ax.set_title(f"{phase}: {title}")
            ax.set_xlabel("global step")
            ax.grid(alpha=0.3)
            if keys:
                ax.legend(fontsize=7)
        fig.tight_layout()
        path = run.plots / f"{phase}.png"
        fig.savefig(path, dpi=100)
        paths.append(path)
    fig, ax = subplots(figsize=(8, 4))
    for phase in phases:
        pts = [(r["update"], r[f"{phase}/loss"]) for r in rows if isinstance(r.get(f"{phase}/loss"), (int, float))]
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, label=phase)
    ax.set_xlabel("global step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = run.plots / "losses.png"
    fig.savefig(path, dpi=100)
    return [*paths, path]

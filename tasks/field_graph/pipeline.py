"""The three models and the pieces every loss and the evaluation share: encode, match slots,
vectorize, embed, act. Pure functions of (models, cfg, params, batch)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import cross_encoder as cross_lib
from . import data as data_lib
from . import demos as demos_lib
from . import encoder as enc_lib
from . import field as field_lib
from . import text as text_lib
from . import vectorizer as vec_lib
from .config import Config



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


def param_shapes(cfg: Config, key: jax.Array) -> dict:
    """The shapes of `init_params` (traced, not compiled): a template to restore checkpoints onto."""
    return _init_program(cfg).eval_shape(*jax.random.split(key, 4))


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


def matched_slots(cfg: Config, enc_out: dict, objects, masks: jax.Array | None = None) -> jax.Array:
    """[B, S]: slot of each padded ground-truth column, per scene; `masks` [B, N, H, W] (the
    objects' masks in each encoded view) let training's matching weigh the attention too."""
    return jax.vmap(lambda o, g, m: enc_lib.match(o, g, cfg.encoder, cfg.encoder_loss, m))(enc_out, objects, masks)  # None maps to None


def view_masks(batch: data_lib.SceneBatch, view: jax.Array) -> jax.Array:
    """[B] view index -> the objects' masks in those views [B, N, H, W]."""
    return batch.masks[jnp.arange(view.shape[0]), view]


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


def concat_trees(*trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def split_tree(tree, n: int):
    return [jax.tree.map(lambda x: x[i * (x.shape[0] // n):(i + 1) * (x.shape[0] // n)], tree) for i in range(n)]


def contrastive_vectors(models, cfg, params, batch, out_a, out_b, slot_a, slot_b, key):
    """Scene vectors of views a and b and of their material-swapped hard negatives."""
    k_swap, k_noise = jax.random.split(key)
    swapped = data_lib.swap_materials(k_swap, batch.objects)
    objects = concat_trees(batch.objects, batch.objects, swapped, swapped)
    physics = slot_physics(cfg, jnp.concatenate([slot_a, slot_b, slot_a, slot_b]), objects, k_noise)
    s = vectorize(models, cfg, params, concat_trees(out_a, out_b, out_a, out_b), physics)
    return split_tree(s, 4)  # s_a, s_b, hard_a, hard_b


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

"""The loss of each staged phase and the end-to-end loss, and what each staged phase trains."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from . import cross_encoder as cross_lib
from . import text as text_lib
from . import vectorizer as vec_lib
from .pipeline import (concat_trees, contrastive_loss, contrastive_vectors, cross_embeddings, encode, encoder_loss, freeze,
                       matched_slots, pick_views, predict_actions, reach_batch, slot_physics, split_tree, temperature, two_views,
                       vectorize, view_masks)



def phase1_loss(models, cfg, params, batch, key):
    params = freeze(params, ("encoder", "field"))
    k_view, k_loss = jax.random.split(key)
    view = jax.random.randint(k_view, (batch.rgb.shape[0],), 0, batch.rgb.shape[1])
    out = encode(models, params, pick_views(batch, view))
    slot_of = matched_slots(cfg, out, batch.objects, view_masks(batch, view))
    return encoder_loss(models, cfg, params, batch, out, slot_of, view, k_loss)


def phase2_loss(models, cfg, params, batch, key):
    params = freeze(params, ("vectorizer",))
    k_view, k_vec = jax.random.split(key)
    B = batch.rgb.shape[0]
    a, b = two_views(k_view, B, batch.rgb.shape[1])
    out = encode(models, params, jnp.concatenate([pick_views(batch, a), pick_views(batch, b)]))
    (out_a, out_b), (slot_a, slot_b) = split_tree(out, 2), split_tree(matched_slots(cfg, out, concat_trees(batch.objects, batch.objects)), 2)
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
    both = concat_trees(batch, batch)
    slot_of = matched_slots(cfg, out, both.objects, jnp.concatenate([view_masks(batch, a), view_masks(batch, b)]))
    (out_a, out_b), (slot_a, slot_b) = split_tree(out, 2), split_tree(slot_of, 2)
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

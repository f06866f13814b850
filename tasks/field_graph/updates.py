"""Learners, optimisers and learning-rate / loss-weight schedules, and the compiled updates."""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from . import data as data_lib
from .config import Config, PhaseConfig, e2e_steps
from .losses import STAGED_LOSSES, e2e_loss, staged_trainable
from .pipeline import Models, build_models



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


def phase_lr(pc: PhaseConfig) -> optax.ScalarOrSchedule:
    """The phase's learning rate over its own optimiser steps (each phase starts a fresh optimiser)."""
    if pc.lr_schedule == "constant":
        return pc.lr
    start = max(int(round(pc.decay_from * pc.steps)), pc.warmup_steps)
    ramp = optax.linear_schedule(0.0, pc.lr, pc.warmup_steps) if pc.warmup_steps else optax.constant_schedule(pc.lr)
    decay = optax.cosine_decay_schedule(pc.lr, max(pc.steps - start, 1), pc.final_lr_fraction)
    return optax.join_schedules([ramp, decay], [start])


def staged_optimizer(cfg: Config, phase: str) -> optax.GradientTransformation:
    pc: PhaseConfig = getattr(cfg.train, phase)
    trainable = staged_trainable(phase)
    labels = lambda params: jax.tree_util.tree_map_with_path(lambda p, _: "train" if trainable(p) else "frozen", params)  # noqa: E731
    return optax.chain(optax.clip_by_global_norm(cfg.train.grad_clip),
                       optax.multi_transform({"train": optax.adamw(phase_lr(pc), weight_decay=cfg.train.weight_decay),
                                              "frozen": optax.set_to_zero()}, labels))


def e2e_segment(cfg: Config, step: jax.Array) -> jax.Array:
    warm, joint, _ = e2e_steps(cfg)
    return (step >= warm).astype(jnp.int32) + (step >= warm + joint).astype(jnp.int32)


def e2e_lr(cfg: Config) -> Callable[[jax.Array], jax.Array]:
    """Learning rate per end-to-end step: warm-up, joint (constant or cosine over the segment), refinement."""
    e = cfg.end_to_end
    warm, joint, _ = e2e_steps(cfg)
    joint_lr = optax.cosine_decay_schedule(e.lr, max(joint, 1), e.final_lr_fraction) if e.lr_schedule == "cosine" else optax.constant_schedule(e.lr)

    def lr(count):
        count = jnp.asarray(count)
        per_segment = [jnp.float32(e.warmup_lr), jnp.asarray(joint_lr(jnp.maximum(count - warm, 0)), jnp.float32), jnp.float32(e.refine_lr)]
        return jnp.stack(per_segment)[e2e_segment(cfg, count)]

    return lr


def e2e_optimizer(cfg: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.train.grad_clip), optax.adamw(e2e_lr(cfg), weight_decay=cfg.train.weight_decay))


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

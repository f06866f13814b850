"""Held-out evaluation: one compiled program over a fixed scene set, the metric suite, the targets."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import cross_encoder as cross_lib
from . import data as data_lib
from . import demos as demos_lib
from . import encoder as enc_lib
from . import text as text_lib
from . import vectorizer as vec_lib
from .config import Config, EvalConfig, make_key
from .pipeline import (build_models, contrastive_vectors, cross_embeddings, encode, field_apply, matched_slots, predict_actions,
                       reach_batch)

EVAL_VIEWS = (0, 2)  # front and angle1: the two cameras of the held-out retrieval pairs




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

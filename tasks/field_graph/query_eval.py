"""The query API's answers from what the pipeline believes, checked against MJX on held-out scenes.

Each held-out scene is sampled, settled in MJX (with `scenes.labels: mjx`; the generator's
support tree and poses with `labels: generator`, as in training) and rendered from the
evaluation camera. The same questions are then asked twice through `SceneQuery`:

* ground truth: `SceneQuery.ground_truth(objects, labels)` over the settled scene (catalogue
  materials, MJX's support relation, MJX for the what-if);
* predicted: `SceneQuery.predicted` over what the trained pipeline read from the one image:
  the encoder's slots (poses, existence, latents z_i), its graph (contact probabilities) and the
  belief field conditioned on z_i (volume from the SDF, density and friction heads).

Slots are put in correspondence with the scene's objects by the same Hungarian matching as in
training (the evaluation needs to know which object an answer is about); an object whose slot
says "no object" (existence < 0.5) is missed and every answer about it counts as wrong.

The support relation of the predicted graph: object a rests on object b when their contact
probability exceeds 0.5 and a's predicted centre is higher; an object resting on no object
rests on the table. For the what-if the predicted scene needs MJX primitives; it takes the
true shapes and sizes (the field has no primitive extraction) with the predicted poses and the
believed masses and frictions, so its errors are those of pose, graph and material beliefs;
that believed scene is first brought to rest in MJX (a belief is rarely exactly at rest), then
each object is removed from it.

Metrics (per object unless said):

* grasp band: F_min = m g / (2 mu). `f_min_within_factor`: predicted within a factor AGREE_FACTOR (1.25) of
  the truth; `f_min_95_coverage`: the truth inside the predicted 95 % interval (calibration);
  median |log ratio| of F_min, mass and friction. The field has no crush head, so the predicted
  F_max is always "unknown"; `f_max_finite_true` is the share of objects that can be crushed.
* support chain: `exact_accuracy`, the whole chain to the table equal to MJX's; baseline:
  "everything rests on the table".
* what-if remove: every object removed in turn, the set of objects that fall (> 1 cm drop)
  compared; `exact_accuracy` per removal, `per_object_accuracy` per (removal, other object);
  baseline: "nothing falls".
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.tasks.tabletop import render as render_lib
from mjxlab.tasks.tabletop import scenes

from . import data as data_lib
from . import field as field_lib
from . import query as query_lib

EVAL_VIEW = "angle1"
AGREE_FACTOR = 1.25


def graph_support(pos: np.ndarray, contact_prob: np.ndarray, exists: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """[N, N+1] bool support relation (column N = table) from a predicted graph: a on b when
    they are in contact and a is higher; a on the table when it rests on no object."""
    pos, exists = np.asarray(pos), np.asarray(exists, bool)
    N = pos.shape[0]
    both = exists[:, None] & exists[None, :] & ~np.eye(N, dtype=bool)
    on_obj = both & (np.asarray(contact_prob) > threshold) & (pos[:, None, 2] > pos[None, :, 2])
    on_table = exists & ~on_obj.any(1)
    return np.concatenate([on_obj, on_table[:, None]], 1)


@functools.lru_cache(maxsize=4)
def _scene_programs(cfg: data_lib.SceneDataConfig):
    """(key -> sampled Objects, Objects -> [H, W, 3] image from the evaluation camera), jitted."""
    scfg = data_lib.scene_config(cfg)
    cam = render_lib.named_camera(EVAL_VIEW, cfg.image_size, cfg.image_size)
    sample = jax.jit(lambda key: scenes.sample_objects(jax.random.split(key)[0], scfg))  # the labeller's key split
    render = jax.jit(lambda obj: scenes.render_views(obj, [cam])["rgb"][0])
    return sample, render


def predicted_query(field: field_lib.BeliefField, params: dict, pred: dict, objects: scenes.Objects,
                    scene_cfg: scenes.SceneConfig) -> query_lib.SceneQuery:
    """SceneQuery over the pipeline's beliefs about one scene (slots already matched to objects)."""
    detected = np.asarray(objects.exists) & (np.asarray(pred["exist_prob"]) > 0.5)
    N = detected.shape[0]
    beliefs = query_lib.FieldBeliefs(
        params["field"], jnp.asarray(pred["z"]), jnp.asarray(pred["pos"]), jnp.asarray(pred["quat"]), jnp.asarray(detected),
        jnp.asarray(graph_support(pred["pos"], pred["contact_prob"], detected)), jnp.full((N,), jnp.inf), jnp.zeros((N,)),
        field)
    return query_lib.SceneQuery.predicted(beliefs, scene_cfg, template=objects)


def _log_ratio(pred: float, true: float) -> float:
    """|ln(pred / true)|; inf when the prediction is 0 or unbounded (e.g. no volume inside the SDF)."""
    return abs(math.log(pred / true)) if pred > 0 and true > 0 and math.isfinite(pred) else math.inf


def compare_scene(truth: query_lib.SceneQuery, pred: query_lib.SceneQuery, what_if: bool) -> list[dict]:
    """One row per object of the scene: the ground-truth and predicted answers side by side."""
    exists = np.asarray(truth.beliefs.exists)
    detected = np.asarray(pred.beliefs.exists)
    present = [int(k) for k in np.flatnonzero(exists)]
    rows = []
    for k in present:
        t_band, t_chain = truth.grasp_band(k), truth.support_chain(k)["chain"]
        row = {"object": k, "others": [j for j in present if j != k], "detected": bool(detected[k]), "f_min_true_N": t_band["f_min_N"],
               "f_max_true_N": t_band["f_max_N"], "chain_true": t_chain}
        if detected[k]:
            p_band = pred.grasp_band(k)
            row |= {"f_min_pred_N": p_band["f_min_N"], "f_min_95_pred_N": p_band["f_min_95_N"],
                    "mass_log_ratio": _log_ratio(p_band["mass_kg"], t_band["mass_kg"]),
                    "friction_log_ratio": _log_ratio(p_band["friction"], t_band["friction"]),
                    "chain_pred": pred.support_chain(k)["chain"]}
        if what_if:
            row["falls_true"] = truth.what_if_remove(k)["falls"]
            if detected[k]:
                row["falls_pred"] = pred.what_if_remove(k)["falls"]
        rows.append(row)
    return rows


def summarize(rows: list[dict]) -> dict:
    """Host side: the accuracy figures from compare_scene rows (misses count as wrong)."""
    n = len(rows)
    det = [r for r in rows if r["detected"]]
    f_ratio = [_log_ratio(r["f_min_pred_N"], r["f_min_true_N"]) for r in det]
    agree = sum(x <= math.log(AGREE_FACTOR) for x in f_ratio)
    covered = sum(lo <= r["f_min_true_N"] <= hi for r in det for lo, hi in [r["f_min_95_pred_N"]])
    median = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    chain_ok = sum(r["chain_pred"] == r["chain_true"] for r in det)
    on_table = sum(r["chain_true"] == [r["object"], query_lib.TABLE] for r in rows)
    out = {
        "objects": n, "detected_fraction": len(det) / max(n, 1),
        "grasp_band": {"agree_factor": AGREE_FACTOR, "f_min_within_factor": agree / max(n, 1), "f_min_95_coverage": covered / max(n, 1),
                       "f_min_median_abs_log_ratio": median(f_ratio),
                       "mass_median_abs_log_ratio": median([r["mass_log_ratio"] for r in det]),
                       "friction_median_abs_log_ratio": median([r["friction_log_ratio"] for r in det]),
                       "f_max_finite_true": sum(r["f_max_true_N"] is not None for r in rows) / max(n, 1),
                       "f_max_predicted": "unknown for every object (the field has no crush head)"},
        "support_chain": {"exact_accuracy": chain_ok / max(n, 1), "baseline_all_on_table": on_table / max(n, 1),
                          "stacked_fraction_true": 1 - on_table / max(n, 1)},
    }
    if rows and "falls_true" in rows[0]:
        exact = sum(r["detected"] and sorted(r["falls_pred"]) == sorted(r["falls_true"]) for r in rows)
        nothing = sum(not r["falls_true"] for r in rows)
        pairs = sum(len(r["others"]) for r in rows)
        pairs_ok = sum((j in r["falls_true"]) == (j in r["falls_pred"]) for r in rows if r["detected"] for j in r["others"])
        out["what_if_remove"] = {"exact_accuracy": exact / max(n, 1), "baseline_nothing_falls": nothing / max(n, 1),
                                 "per_object_accuracy": pairs_ok / max(pairs, 1),
                                 "removals_with_a_fall_true": 1 - nothing / max(n, 1)}
    return out


def evaluate(cfg, params: dict, read_slots, field: field_lib.BeliefField, n_scenes: int, seed: int,
             what_if: bool = True) -> dict:
    """Query accuracy of the pipeline (`params` of `cfg`, a field_graph job Config) on
    `n_scenes` held-out scenes drawn from their own key stream `seed`. `read_slots(params, image,
    objects)` -> the matched slots' beliefs (job.make_slot_reader)."""
    t0 = time.time()
    data_cfg = cfg.scenes
    if what_if and data_cfg.settle_steps <= 0:
        raise ValueError("the what-if queries step MJX: scenes.settle_steps must be > 0 (or turn eval.query_what_if off)")
    scene_cfg = data_lib.scene_config(data_cfg)
    sample, render = _scene_programs(data_cfg)
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed, impl=cfg.train.prng_impl), 2), n_scenes)
    rows = []
    for i in range(n_scenes):
        objects = jax.device_get(sample(keys[i]))
        labels = jax.device_get(query_lib._settle(scene_cfg)(objects)) if data_cfg.labels == "mjx" else None
        truth = query_lib.SceneQuery.ground_truth(objects, labels, scene_cfg)
        image = render(truth.scene_objects)
        pred = predicted_query(field, params, jax.device_get(read_slots(params, image, truth.scene_objects)),
                               truth.scene_objects, scene_cfg)
        if what_if:  # the believed scene, brought to rest in MJX before anything is removed
            pred.scene_objects = jax.device_get(query_lib._settle(scene_cfg)(pred.scene_objects)).objects
        rows += [r | {"scene": i} for r in compare_scene(truth, pred, what_if)]
    return {"scenes": n_scenes, "seed": seed, "camera": EVAL_VIEW, "labels": data_cfg.labels, "settle_steps": data_cfg.settle_steps,
            **summarize(rows), "seconds": time.time() - t0, "rows": rows}

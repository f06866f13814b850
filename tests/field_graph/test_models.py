"""The three-model field-graph pipeline on its CPU preset (configs/field_graph_quick.yaml):
Hungarian matching, InfoNCE, GNN existence masking, material-swap hard negatives, a few training
steps per model, and `mjxlab train` end to end with resume.

The scenes, parameters and compiled updates are shared: the fixtures use the quick config, and
`updates.staged_program` caches one compiled update per (config, phase), so the in-process
`mjxlab train` of the last test reuses what the training tests compiled.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxlab import cli
from mjxlab import config as config_lib
from mjxlab.run.rundir import RunDir, read_jsonl
from mjxlab.tasks.field_graph import data as data_lib
from mjxlab.tasks.field_graph import config as fg_config
from mjxlab.tasks.field_graph import encoder as enc_lib
from mjxlab.tasks.field_graph import held_out, job, pipeline, updates
from mjxlab.tasks.field_graph import text as text_lib
from mjxlab.tasks.field_graph import vectorizer as vec_lib
from mjxlab.tasks.tabletop import render

QUICK = Path(__file__).resolve().parents[2] / "configs" / "field_graph_quick.yaml"


@pytest.fixture(scope="module")
def cfg():
    return config_lib.load_config(QUICK)


@pytest.fixture(scope="module")
def scenes(cfg):
    return data_lib.make_sampler(cfg.scenes, cfg.train.batch_size)(fg_config.make_key(cfg, 0))


@pytest.fixture(scope="module")
def init(cfg):
    return pipeline.init_params(cfg, fg_config.make_key(cfg, cfg.train.seed))


def test_hungarian_matching_recovers_a_known_permutation(cfg):
    # hand-computed 3x3: greedy takes the 0 at (1, 1) and pays 4 + 0 + 2 = 6 (or worse); the
    # optimum is (0, 1), (1, 0), (2, 2) = 1 + 2 + 2 = 5, i.e. column j goes to slot [1, 0, 2][j]
    cost = jnp.array([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    np.testing.assert_array_equal(np.asarray(enc_lib.assign(cost)), [1, 0, 2])

    # through the encoder's pose + existence cost: 4 slots, 3 objects (one padded column); the
    # slots hold the objects in the order perm, the spare slot predicts "no object"
    gt_pos = jnp.array([[0.1, 0.0, 0.02], [-0.1, 0.1, 0.03], [0.0, -0.15, 0.05], [0.0, 0.0, 0.0]])
    gt_exists = jnp.array([True, True, True, False])
    perm = jnp.array([2, 0, 3, 1])  # slot s holds object perm[s] (3 = the padding column)
    pos = gt_pos[perm] + 0.003
    quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (4, 1))
    exist_logit = jnp.where(gt_exists[perm], 5.0, -5.0)
    c = enc_lib.matching_cost(pos, quat, exist_logit, gt_pos, quat, gt_exists, cfg.encoder.position_unit, 0.1)
    slot_of = np.asarray(enc_lib.assign(c))
    np.testing.assert_array_equal(np.asarray(perm)[slot_of], np.arange(4))  # column j -> the slot holding j


def test_mask_matching_follows_the_attention_when_the_poses_say_nothing(cfg):
    # every slot predicts the same pose and existence, so poses alone cannot tell the slots
    # apart; with the mask term, the slot attending each object's cells is given that object
    S, M = 4, 16
    gt_pos = jnp.array([[0.1, 0.0, 0.02], [-0.1, 0.1, 0.03], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    gt_exists = jnp.array([True, True, False, False])
    masks = jnp.zeros((S, M)).at[0, 0:4].set(1.0).at[1, 8:12].set(1.0)  # object 0 in cells 0-3, object 1 in 8-11
    attention = jnp.full((S, M), 0.1).at[3, 0:4].set(0.7).at[1, 8:12].set(0.7)  # slot 3 looks at object 0, slot 1 at object 1
    pos = jnp.zeros((S, 3))
    quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (S, 1))
    logits = jnp.zeros(S)
    args = (pos, quat, logits, gt_pos, quat, gt_exists, cfg.encoder.position_unit, 0.1)
    slot_of = np.asarray(enc_lib.assign(enc_lib.matching_cost(*args, attention, masks, mask_weight=1.0)))
    assert slot_of[0] == 3 and slot_of[1] == 1
    np.testing.assert_array_equal(enc_lib.matching_cost(*args, attention, masks, mask_weight=0.0), enc_lib.matching_cost(*args))


def test_info_nce_matches_a_hand_computed_2x2_case():
    a = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    p = jnp.array([[1.0, 0.0], [0.6, 0.8]])
    t = 0.5
    # logits a p^T / t: row 0 = [2, 1.2], row 1 = [0, 1.6]; the diagonal are the positives
    expected = 0.5 * (math.log(1 + math.exp(-0.8)) + math.log(1 + math.exp(-1.6)))
    assert float(vec_lib.info_nce(a, p, t)) == pytest.approx(expected, rel=1e-5)
    # a hard negative per row (cosine 0 to its anchor) joins the denominator with logit 0
    h = jnp.array([[0.0, 1.0], [1.0, 0.0]])
    with_hard = 0.5 * ((math.log(math.exp(2) + math.exp(1.2) + 1) - 2) + (math.log(1 + math.exp(1.6) + 1) - 1.6))
    assert float(vec_lib.info_nce(a, p, t, h)) == pytest.approx(with_hard, rel=1e-5)


def _graph(key, S, cfg):
    k = jax.random.split(key, 6)
    return dict(z=jax.random.normal(k[0], (1, S, cfg.encoder.latent_dim)), pose=jax.random.normal(k[1], (1, S, 7)),
                existence=jnp.ones((1, S)).at[0, 2].set(0.0),
                edge_features=jax.random.normal(k[2], (1, S, S, cfg.encoder.edge_dim)),
                contact_prob=jax.random.uniform(k[3], (1, S, S)), physics=jax.random.normal(k[4], (1, S, 2)))


def test_gnn_masking_a_non_existent_node_does_not_change_s(cfg, init):
    S = cfg.encoder.n_slots
    vec = vec_lib.StateVectorizer(cfg.vectorizer)
    apply = jax.jit(lambda g: vec.apply(init["vectorizer"], **g))
    g = _graph(jax.random.key(0), S, cfg)
    other = _graph(jax.random.key(1), S, cfg)  # different values everywhere
    ghost = dict(g)  # ... but only node 2 (existence 0) takes them
    for name in ("z", "pose", "physics"):
        ghost[name] = g[name].at[0, 2].set(other[name][0, 2])
    for name in ("edge_features", "contact_prob"):
        ghost[name] = g[name].at[0, 2, :].set(other[name][0, 2, :]).at[0, :, 2].set(other[name][0, :, 2])
    np.testing.assert_allclose(np.asarray(apply(ghost)), np.asarray(apply(g)), atol=1e-6)
    moved = dict(g, z=g["z"].at[0, 1].set(other["z"][0, 1]))  # an existing node does change s
    assert np.abs(np.asarray(apply(moved)) - np.asarray(apply(g))).max() > 1e-3


def test_swapped_materials_are_a_hard_negative(cfg, init, scenes):
    obj = jax.tree.map(lambda x: x[:4], scenes.objects)
    swapped = jax.vmap(data_lib.swap_materials)(jax.random.split(jax.random.key(3), 4), obj)
    cams = [render.named_camera(n, 16, 16) for n in data_lib.VIEWS]
    views = jax.jit(jax.vmap(lambda o: render.render(o, cams[0])[0]))
    np.testing.assert_array_equal(np.asarray(views(obj)), np.asarray(views(swapped)))  # identical images
    ex = np.asarray(obj.exists)
    assert (np.asarray(obj.material)[ex] != np.asarray(swapped.material)[ex]).all()  # different material labels
    assert (np.asarray(obj.mass)[ex] != np.asarray(swapped.mass)[ex]).all()

    # the held-out evaluation program (shared with the pipeline test) scores view b against its
    # material-swapped twin: same images, same encoder output, different material beliefs
    raw = held_out.make_eval_chunk(cfg)(init, scenes, fg_config.make_key(cfg, 4))
    s_a, s_b, hard_b = raw["s_a"], raw["s_b"], raw["hard_b"]
    assert np.abs(np.asarray(hard_b) - np.asarray(s_b)).max() > 1e-4  # physics reaches s
    t = cfg.vectorizer.temperature
    assert float(vec_lib.info_nce(s_a, s_b, t, hard_b)) > float(vec_lib.info_nce(s_a, s_b, t))  # it is in the denominator
    # a vision-only s cannot separate it: the hard negative ties with the positive, loss >= log 2
    assert float(vec_lib.info_nce(s_a, s_b, t, s_b)) >= math.log(2) - 1e-6
    with pytest.raises(config_lib.ConfigError, match="physics_input=measured"):
        vec_lib.check(vec_lib.VectorizerConfig(physics_input="none", hard_negatives=True))


def test_a_field_latent_size_that_disagrees_with_the_encoder_is_refused_by_name():
    with pytest.raises(config_lib.ConfigError, match="field.latent_dim=64 but encoder.latent_dim=16"):
        fg_config.check(config_lib.load_config(QUICK, ["field.latent_dim=64"]))


def test_scene_text_round_trips_through_the_generator_vocabulary(scenes):
    obj = jax.tree.map(lambda x: x[0], scenes.objects)
    ids = np.asarray(jax.jit(text_lib.describe)(obj))
    txt = text_lib.decode(ids)
    n = int(np.asarray(obj.exists).sum())
    assert txt.startswith(f"{n} object") and txt.count("kg") == n and "mu=" in txt
    np.testing.assert_array_equal(text_lib.encode(txt, len(ids)), ids)
    assert (text_lib.encode("reach the lightest object", 8) == np.asarray(text_lib.instruction(1))).all()


@pytest.mark.parametrize("phase", fg_config.STAGED_PHASES)
def test_each_model_trains_and_its_loss_falls(cfg, init, scenes, phase):
    tx, update = updates.staged_program(cfg, phase)
    learner = updates.new_learner(cfg, init, tx, fg_config.make_key(cfg, 1))
    losses = []
    for _ in range(10):  # the same batch every step: the loss must fall
        learner, metrics = update(learner, scenes)
        losses.append(float(metrics["loss"]))
    assert np.isfinite(losses).all(), losses
    assert np.mean(losses[-2:]) < losses[0], losses
    frozen = [k for k in fg_config.MODEL_KEYS if k not in {"phase1": ("encoder", "field"), "phase2": ("vectorizer",)}.get(phase, ("cross",))]
    for k in frozen:  # the other models stay exactly as they were
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), learner.params[k], init[k])


def test_end_to_end_schedule_has_the_staged_budget_and_freezes_the_encoder_in_refinement(cfg):
    warm, joint, refine = fg_config.e2e_steps(cfg)
    t = cfg.train
    assert warm + joint + refine == t.phase1.steps + t.phase2.steps + t.phase3a.steps + t.phase3b.steps
    segment = [int(updates.e2e_segment(cfg, jnp.int32(s))) for s in (0, warm - 1, warm, warm + joint - 1, warm + joint)]
    assert segment == [0, 0, 1, 1, 2]
    weights, masks = zip(*(updates.e2e_weights(cfg, jnp.int32(k)) for k in range(3)))
    assert float(weights[0]["action"]) == 0 and float(weights[1]["action"]) > 0 and float(weights[2]["sup"]) == 0
    assert float(masks[0]["cross"]) == 0 and float(masks[2]["encoder"]) == 0 and float(masks[2]["field"]) == 0
    assert all(float(m["vectorizer"]) == 1 for m in masks)  # the action loss reaches it in every phase


def test_quick_pipeline_trains_every_phase_and_resumes(tmp_path, capsys):
    assert cli.main(["train", str(QUICK), "--runs", str(tmp_path)]) == 0
    (run_path,) = list(tmp_path.iterdir())
    run = RunDir(run_path)
    rows = read_jsonl(run.metrics_file)
    for phase in fg_config.STAGED_PHASES:
        assert any(f"{phase}/loss" in r for r in rows), phase
        assert any(any(k.startswith(f"{phase}/eval/") for k in r) for r in rows), phase
        assert (run.checkpoints / phase).is_dir() and (run.plots / f"{phase}.png").is_file()
    assert any("phase1/eval/pos_err_cm" in r and "phase3b/eval/task_success" not in r for r in rows)
    done = json.loads((run.path / "phases.json").read_text())["done"]
    assert list(done) == list(fg_config.STAGED_PHASES)
    final = json.loads((run.path / "final_metrics.json").read_text())["staged"]["final"]
    assert final["expert_success"] == 1.0  # the scripted demonstrator solves its own task
    assert {"pos_err_cm", "contact_f1", "retrieval_acc", "probe_r2_mass", "text_retrieval_acc", "task_success"} <= set(final)

    capsys.readouterr()
    assert cli.main(["train", "--resume", str(run.path)]) == 0  # everything done: nothing retrains
    assert capsys.readouterr().out.count("done before: skipped") == 4
    assert len(read_jsonl(run.metrics_file)) == len(rows)

    # an unfinished phase continues from its checkpoint (here its last one: it only re-evaluates)
    log = json.loads((run.path / "phases.json").read_text())
    del log["done"]["phase3b"]
    (run.path / "phases.json").write_text(json.dumps(log))
    assert cli.main(["train", "--resume", str(run.path)]) == 0
    out = capsys.readouterr().out
    # phase3b's last checkpoint: optimiser steps over all phases (60 + 40 + 40 + 40), its own 40th
    assert out.count("done before: skipped") == 3 and "phase3b: resumed from" in out and "at optimizer_steps 180 (phase3b/step 40)" in out

    report = job.evaluate(run)
    assert set(report["staged"]["targets"]) >= {"phase1/pos_err_cm", "phase1/contact_f1", "phase2/probe_r2_mass",
                                                "phase2/retrieval_acc", "phase3a/text_retrieval_acc", "phase3b/task_success"}
    assert (run.eval / "targets.json").is_file()
    queries = report["staged"]["queries"]  # the query API from the pipeline's beliefs vs the truth
    assert queries["scenes"] == 4 and queries["objects"] >= 4
    assert {"grasp_band", "support_chain"} <= set(queries) and "what_if_remove" not in queries
    rows = json.loads((run.eval / "query_rows.json").read_text())["staged"]
    assert len(rows) == queries["objects"] and all("chain_true" in r for r in rows)


def test_a_cosine_phase_schedule_ramps_decays_to_its_floor_and_bad_values_are_refused_by_name():
    cfg = config_lib.load_config(QUICK, ["train.phase1.steps=100", "train.phase1.lr=0.01", "train.phase1.lr_schedule=cosine",
                                         "train.phase1.warmup_steps=10", "train.phase1.final_lr_fraction=0.1"])
    fg_config.check(cfg)
    lr = updates.phase_lr(cfg.train.phase1)
    assert float(lr(0)) == 0.0 and float(lr(5)) == pytest.approx(0.005) and float(lr(10)) == pytest.approx(0.01)
    assert float(lr(55)) == pytest.approx(0.01 * (0.1 + 0.9 * 0.5), rel=1e-5)  # half-way down the cosine
    assert float(lr(100)) == pytest.approx(0.001)
    assert updates.phase_lr(config_lib.load_config(QUICK).train.phase1) == config_lib.load_config(QUICK).train.phase1.lr  # default: constant
    held = updates.phase_lr(config_lib.load_config(QUICK, ["train.phase1.steps=100", "train.phase1.lr=0.01", "train.phase1.lr_schedule=cosine",
                                                           "train.phase1.decay_from=0.5"]).train.phase1)
    assert float(held(0)) == float(held(50)) == pytest.approx(0.01) and float(held(75)) == pytest.approx(0.00525) and float(held(100)) == pytest.approx(0.0005)
    e2e = config_lib.load_config(QUICK, ["end_to_end.lr_schedule=cosine", "end_to_end.final_lr_fraction=0.1"])
    warm, joint, refine = fg_config.e2e_steps(e2e)
    e2e_lr, e = updates.e2e_lr(e2e), e2e.end_to_end
    assert float(e2e_lr(0)) == pytest.approx(e.warmup_lr) and float(e2e_lr(warm)) == pytest.approx(e.lr)
    assert float(e2e_lr(warm + joint - 1)) == pytest.approx(0.1 * e.lr, rel=0.05)  # the joint segment decays ...
    assert float(e2e_lr(warm + joint)) == pytest.approx(e.refine_lr)  # ... and the refinement keeps its own rate
    for item, match in [("train.phase2.lr_schedule=linear", "train.phase2.lr_schedule='linear'"),
                        ("train.phase1.warmup_steps=5000", "train.phase1.warmup_steps=5000"),
                        ("train.phase3b.decay_from=1.5", "train.phase3b.decay_from=1.5"),
                        ("end_to_end.lr_schedule=step", "end_to_end.lr_schedule='step'")]:
        with pytest.raises(config_lib.ConfigError, match=match):
            fg_config.check(config_lib.load_config(QUICK, [item]))

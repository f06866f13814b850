"""Belief field (Appendix A), Experiment D's training and the query API against hand formulas
and MJX. Tiny sizes: one MJX compilation (a two-object scene) and a few small field programs."""

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxlab import config
from mjxlab.tasks.field_graph import field as F
from mjxlab.tasks.field_graph import query as Q
from mjxlab.tasks.field_graph import query_eval
from mjxlab.tasks.field_graph.experiments import neural_field
from mjxlab.tasks.tabletop import materials, scenes, sdf

ROOT = Path(__file__).resolve().parents[2]
G = 9.81

QUICK = config.build(neural_field.Config, config.read_yaml(ROOT / "configs/field_graph/neural_field_quick.yaml"))
TINY = QUICK.field.build()  # the quick preset's field: its init compiles once for this whole file
DIRECTIONAL_KEYS = {f"{head}{part}" for head in ("friction", "stiffness", "conductivity")
                    for part in ("", "_log_mean", "_log_sigma")} | {"color", "opacity"}


@pytest.fixture(scope="module")
def tiny():
    return F.init_field(TINY, jax.random.PRNGKey(0)), jax.jit(TINY.apply)


def test_field_shapes_and_direction_reaches_only_directional_heads(tiny):
    variables, apply = tiny
    x = 0.02 * jax.random.normal(jax.random.PRNGKey(1), (2, 5, 3))
    z = jnp.linspace(-1.0, 1.0, TINY.latent_dim)  # one latent broadcast over every point
    t = jnp.zeros((2, 5))
    out_a = apply(variables, x, jnp.broadcast_to(jnp.array([1.0, 0, 0]), x.shape), t, z)
    out_b = apply(variables, x, jnp.broadcast_to(jnp.array([0.0, 0.6, 0.8]), x.shape), t, z)
    tails = {"velocity": (3,), "stress": (6,), "strain": (6,), "color": (3,), "class_logits": (TINY.num_classes,),
             "affordance_logits": (TINY.num_affordances,)}
    for key in ("sdf_mean", "sdf_sigma", "density", "density_log_sigma", "temperature", "restitution_alpha",
                "poisson", "friction", "stiffness", "conductivity", "opacity", *tails):
        assert out_a[key].shape == (2, 5, *tails.get(key.removesuffix("_mean"), ())), key
    assert (out_a["sdf_sigma"] > 0).all() and (out_a["poisson"] <= 0.5).all()
    for key in out_a:
        depends_on_d = not np.allclose(out_a[key], out_b[key])
        assert depends_on_d == (key in DIRECTIONAL_KEYS), key
    assert set(F.HEAD_SUPERVISION) >= {"sdf", "density", "friction", "temperature", "stress", "strain", "conductivity"}
    assert F.HEAD_SUPERVISION["temperature"] == "unsupervised" and F.HEAD_SUPERVISION["sdf"] == "supervised"


def test_gate_returns_the_prior_far_from_the_surface(tiny):
    variables, apply = tiny
    x = 0.02 * jax.random.normal(jax.random.PRNGKey(2), (2, 5, 3))
    d = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), x.shape)

    def with_sdf_bias(b):  # push sdf_mean (column 0 of the fused heads) to b * position_scale
        return jax.tree_util.tree_map_with_path(
            lambda path, v: v.at[0].set(b) if "position_heads" in str(path) and "bias" in str(path) else v, variables)

    z = jnp.zeros(TINY.latent_dim)
    far = apply(with_sdf_bias(10.0), x, d, jnp.zeros((2, 5)), z)  # ~1 m outside
    p = F.FieldPrior()
    assert float(far["material_gate"].max()) < 1e-6
    for name in F.LOGNORMAL_HEADS:
        np.testing.assert_allclose(far[name], getattr(p, name)[0], rtol=1e-4)
        np.testing.assert_allclose(far[f"{name}_log_sigma"], getattr(p, name)[1], rtol=1e-4)
    np.testing.assert_allclose(far["restitution"], 0.5, rtol=1e-4)
    np.testing.assert_allclose(far["temperature"], p.temperature[0], rtol=1e-6)
    np.testing.assert_allclose(far["stress"], 0.0, atol=1e-3)
    inside = apply(with_sdf_bias(-10.0), x, d, jnp.zeros((2, 5)), z)
    assert float(inside["material_gate"].min()) > 0.999
    assert not np.allclose(inside["friction"], p.friction[0])  # the network speaks, not the prior


def test_autodiff_normal_and_curvature_of_a_sphere_sdf():
    r = 0.03
    sphere = lambda params, x, d, t, z: {"sdf_mean": jnp.linalg.norm(x, axis=-1) - params["r"]}  # noqa: E731
    params = {"r": jnp.float32(r)}
    # by hand: on |x| = r the normal is x / r and the Laplacian of |x| - r is 2 / |x| = 2 / r
    pts = jnp.array([[0.6 * r, 0.0, 0.8 * r], [0.0, -r, 0.0], [2 * r, 2 * r, r]])
    z = jnp.zeros((1,))
    n = F.sdf_normal(sphere, params, pts, z)
    np.testing.assert_allclose(n[0], [0.6, 0.0, 0.8], atol=1e-6)
    np.testing.assert_allclose(n[1], [0.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(n[2], [2 / 3, 2 / 3, 1 / 3], atol=1e-6)
    k = F.sdf_curvature(sphere, params, pts, z)
    np.testing.assert_allclose(k, [2 / r, 2 / r, 2 / (3 * r)], rtol=1e-4)
    loss = F.sdf_loss(sphere, params, z, pts, jnp.array([0.0, 0.0, 2 * r]))
    np.testing.assert_allclose(loss, 0.0, atol=1e-12)


def test_quick_config_training_lowers_the_loss():
    cfg = dataclasses.replace(QUICK, steps=60, log_every=30)
    _, log, _ = neural_field.train(cfg, track_slices=False)
    first, last = log[0], log[-1]
    assert all(np.isfinite(v) for v in last.values())
    assert last["regression"] < 0.5 * first["regression"], log


# ----------------------------------------------------------------------------- query API

SCENE_CFG = scenes.SceneConfig(max_objects=2, settle_steps=60)
BOX_HALF = (0.03, 0.03, 0.04)  # wood block on the table
BALL_R = 0.025  # rubber ball resting on it


def stack_scene() -> scenes.Objects:
    wood, rubber = materials.by_name("wood"), materials.by_name("rubber")
    m_box = wood.density * 8 * BOX_HALF[0] * BOX_HALF[1] * BOX_HALF[2]
    m_ball = rubber.density * 4 / 3 * math.pi * BALL_R**3
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return scenes.Objects(
        shape=jnp.array([sdf.BOX, sdf.SPHERE]), size=f32([BOX_HALF, (BALL_R, 0, 0)]),
        pos=f32([(0, 0, BOX_HALF[2]), (0, 0, 2 * BOX_HALF[2] + BALL_R)]), quat=f32([(1, 0, 0, 0)] * 2),
        exists=jnp.array([True, True]), material=jnp.array([materials.index("wood"), materials.index("rubber")]),
        colour=f32([(0.5, 0.3, 0.1), (0.1, 0.1, 0.1)]), support=jnp.array([scenes.TABLE_SUPPORT, 0]),
        mass=f32([m_box, m_ball]), friction=f32([wood.friction, rubber.friction]),
        restitution=f32([wood.restitution, rubber.restitution]), crush_force=f32([math.inf, math.inf]))


@pytest.fixture(scope="module")
def scene():
    obj = stack_scene()
    labels = jax.device_get(Q._settle(SCENE_CFG)(obj))  # the one MJX compilation of this file
    return obj, labels, Q.SceneQuery.ground_truth(obj, labels, SCENE_CFG)


def test_grasp_band_is_m_g_over_two_mu(scene):
    _, _, q = scene
    box = q.grasp_band(0)
    # by hand: m = 700 kg/m^3 * (0.06 * 0.06 * 0.08) m^3 = 0.2016 kg; F_min = 0.2016 * 9.81 / (2 * 0.4) = 2.4721 N
    assert box["mass_kg"] == pytest.approx(0.2016, rel=1e-5)
    assert box["f_min_N"] == pytest.approx(2.47212, rel=1e-4)
    assert box["f_max_N"] is None and box["safe_band_N"] == [pytest.approx(2.47212, rel=1e-4), None]
    # ball: m = 1100 * 4/3 pi 0.025^3 = 0.071995 kg; F_min = 0.071995 * 9.81 / 1.6 = 0.44142 N
    assert q.grasp_band(1)["f_min_N"] == pytest.approx(0.44142, rel=1e-4)
    with pytest.raises(ValueError, match="not in the scene"):
        q.grasp_band(5)


def test_support_chain_matches_the_mjx_labels(scene):
    obj, labels, q = scene
    np.testing.assert_array_equal(np.asarray(labels.on), np.asarray(scenes.intended_on(obj)))
    assert q.support_chain(1)["chain"] == scenes.support_chain(labels.on, 1) == [1, 0, -1]
    assert q.support_chain(0)["chain"] == [0, -1]
    assert q.support_chain(0)["carried"] == [1]


def test_geometry_and_material_queries(scene):
    _, labels, q = scene
    top = float(labels.objects.pos[1, 2]) + BALL_R
    assert q.sdf([0.0, 0.0, top + 0.05])["sdf_m"] == pytest.approx(0.05, abs=1e-5)
    assert q.sdf([0.0, 0.0, 0.02])["nearest_object"] == 0
    np.testing.assert_allclose(q.normal([0.1, 0.0, 0.04])["normal"], [1, 0, 0], atol=1e-3)
    inside = q.material([0.0, 0.0, 0.02])
    assert inside["object"] == 0 and inside["density"]["value"] == pytest.approx(700.0)
    assert inside["friction"]["value"] == pytest.approx(0.4) and inside["friction"]["sigma"] == 0
    far = q.material([0.0, 0.5, 0.3])  # empty space: the field's prior, with its width
    assert far["friction"]["value"] == pytest.approx(F.FieldPrior().friction[0]) and far["friction"]["sigma"] > 0


def test_contact_response_matches_the_hand_formulas(scene):
    obj, _, q = scene
    m_box, m_ball = (float(m) for m in obj.mass)
    ball = q.contact_response(1, 0)
    # ball on block: N = m_ball g, mu = max(0.8, 0.4), Hertz with R* = r (the block's top is flat)
    N = m_ball * G
    assert ball["upper"] == 1 and ball["lower"] == 0 and ball["model"] == "hertz"
    assert ball["normal_force_N"] == pytest.approx(N, rel=1e-5)
    assert ball["mjx_normal_force_N"] == pytest.approx(N, rel=0.05)  # the simulator agrees
    assert ball["max_static_friction_N"] == pytest.approx(0.8 * N, rel=1e-5)
    (E_r, nu_r), (E_w, nu_w) = Q.ELASTIC["rubber"], Q.ELASTIC["wood"]
    E_star = 1 / ((1 - nu_r**2) / E_r + (1 - nu_w**2) / E_w)
    delta = (9 * N**2 / (16 * BALL_R * E_star**2)) ** (1 / 3)
    assert ball["effective_radius_m"] == pytest.approx(BALL_R, rel=1e-3)
    assert ball["deformation_m"] == pytest.approx(delta, rel=3e-3)
    # block on table: flat punch, footprint 6 cm x 6 cm, rigid table, N = (m_box + m_ball) g
    block = q.contact_response(0, -1)
    N = (m_box + m_ball) * G
    A = 4 * BOX_HALF[0] * BOX_HALF[1]
    assert block["model"] == "flat_punch" and block["max_static_friction_N"] == pytest.approx(0.4 * N, rel=1e-5)
    assert block["mjx_normal_force_N"] == pytest.approx(N, rel=0.05)
    assert block["contact_area_m2"] == pytest.approx(A, rel=0.02)
    assert block["deformation_m"] == pytest.approx(N / (2 * math.sqrt(A / math.pi) * E_w / (1 - nu_w**2)), rel=0.02)


def test_what_if_remove_the_support_makes_the_ball_fall(scene):
    _, _, q = scene
    gone = q.what_if_remove(0)
    assert gone["falls"] == [1], gone
    assert gone["height_drop_m"]["1"] == pytest.approx(2 * BOX_HALF[2], abs=0.01)  # onto the table
    assert gone["support_after"]["1"] == [1, -1]
    assert q.what_if_remove(1)["falls"] == []  # lifting the ball off leaves the block standing


# ----------------------------------------------------------------------------- query accuracy (query_eval)


def test_graph_support_puts_the_higher_of_two_touching_objects_on_the_lower():
    pos = np.array([[0, 0, 0.02], [0, 0, 0.07], [0.2, 0, 0.02], [0.4, 0, 0.3]])
    contact = np.array([[0, 0.9, 0.1, 0], [0.9, 0, 0.2, 0], [0.1, 0.2, 0, 0], [0, 0, 0, 0]])
    on = query_eval.graph_support(pos, contact, exists=np.array([True, True, True, False]))
    expected = np.zeros((4, 5), bool)
    expected[0, 4] = expected[2, 4] = True  # on the table
    expected[1, 0] = True  # touching 0 and higher: on 0, not on the table
    np.testing.assert_array_equal(on, expected)


def test_query_accuracy_of_the_truth_against_itself_is_perfect_and_a_wrong_belief_is_counted(scene):
    _, _, q = scene
    perfect = query_eval.summarize(query_eval.compare_scene(q, q, what_if=True))
    assert perfect["objects"] == 2 and perfect["detected_fraction"] == 1
    assert perfect["grasp_band"]["f_min_within_factor"] == 1 and perfect["grasp_band"]["f_min_95_coverage"] == 1
    assert perfect["support_chain"] == {"exact_accuracy": 1, "baseline_all_on_table": 0.5, "stacked_fraction_true": 0.5}
    # remove the block: the ball falls; remove the ball: nothing does
    assert perfect["what_if_remove"] == {"exact_accuracy": 1, "baseline_nothing_falls": 0.5, "per_object_accuracy": 1,
                                         "removals_with_a_fall_true": 0.5}
    b = q.beliefs
    on_table = np.zeros((2, 3), bool)
    on_table[:, 2] = True  # believes the ball rests on the table
    wrong = dataclasses.replace(q, beliefs=b.replace(on=jnp.asarray(on_table), objects=b.objects.replace(mass=2 * b.objects.mass)))
    scores = query_eval.summarize(query_eval.compare_scene(q, wrong, what_if=False))
    assert scores["support_chain"]["exact_accuracy"] == 0.5  # the block's chain is still right
    assert scores["grasp_band"]["f_min_within_factor"] == 0 and scores["grasp_band"]["f_min_95_coverage"] == 0
    assert scores["grasp_band"]["mass_median_abs_log_ratio"] == pytest.approx(math.log(2), rel=1e-5)
    assert "what_if_remove" not in scores


def test_predicted_query_parks_an_object_the_encoder_did_not_see(scene, tiny):
    obj, labels, q = scene
    variables, _ = tiny
    pred = {"exist_prob": np.array([0.9, 0.2]), "pos": np.asarray(labels.objects.pos), "quat": np.asarray(labels.objects.quat),
            "z": np.zeros((2, TINY.latent_dim), np.float32), "contact_prob": np.array([[0, 0.9], [0.9, 0]])}
    p = query_eval.predicted_query(TINY, {"field": variables}, pred, labels.objects, SCENE_CFG)
    assert p.backend == "belief_field" and p.support_chain(0)["chain"] == [0, -1]
    assert list(np.asarray(p.scene_objects.exists)) == [True, False]
    assert float(p.scene_objects.pos[1, 0]) == pytest.approx(2.3)  # where the generator parks slot 1
    with pytest.raises(ValueError, match="not in the scene"):
        p.grasp_band(1)
    rows = query_eval.compare_scene(q, p, what_if=False)
    assert [r["detected"] for r in rows] == [True, False]
    scores = query_eval.summarize(rows)
    assert scores["detected_fraction"] == 0.5 and scores["support_chain"]["exact_accuracy"] == 0.5


def test_a_believed_stack_rests_on_its_support_before_the_what_if(scene, tiny):
    # pixels put the ball 4 cm off the block's centre (past its 3 cm edge) and 2 cm too high; the
    # contact belief says it rests on the block: the believed scene puts it there, so removing the
    # block drops it, as in the real scene, and removing the ball leaves the block
    obj, labels, q = scene
    variables, _ = tiny
    pos = np.asarray(labels.objects.pos).copy()
    pos[1] += [0.04, 0.0, 0.02]
    pred = {"exist_prob": np.array([0.9, 0.9]), "pos": pos, "quat": np.asarray(labels.objects.quat),
            "z": np.zeros((2, TINY.latent_dim), np.float32), "contact_prob": np.array([[0, 0.9], [0.9, 0]])}
    p = query_eval.predicted_query(TINY, {"field": variables}, pred, labels.objects, SCENE_CFG)
    assert p.support_chain(1)["chain"] == [1, 0, -1]
    block, ball = np.asarray(p.scene_objects.pos)
    assert ball[2] == pytest.approx(block[2] + BOX_HALF[2] + BALL_R, abs=1e-6)  # resting on the block's top
    np.testing.assert_allclose(ball[:2], block[:2])  # centred on it
    assert block[2] == pytest.approx(BOX_HALF[2], abs=1e-6)  # the block on the table
    assert p.what_if_remove(0)["falls"] == [1] and p.what_if_remove(1)["falls"] == []

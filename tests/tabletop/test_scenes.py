"""Scene family: MJX-settled contacts reproduce the generated support chains and weights."""

import jax
import numpy as np
import pytest

from mjxlab.tasks.tabletop import materials, render, scenes, sdf

CFG = scenes.SceneConfig(max_objects=3, settle_steps=60, stack_prob=0.9)  # the default settle (60 steps of 4 ms)
B = 6


@pytest.fixture(scope="module")
def labelled():
    label = jax.jit(jax.vmap(scenes.make_labeller(CFG, 24, 24, n_random_cameras=1)))
    return jax.device_get(label(jax.random.split(jax.random.PRNGKey(0), B)))


def test_scene_solver_caps_reach_the_model_and_bad_caps_are_refused():
    m0, mx = scenes.scene_model(scenes.SceneConfig(max_objects=2, solver_iterations=8, solver_ls_iterations=4))
    assert (m0.opt.iterations, m0.opt.ls_iterations, mx.opt.iterations, mx.opt.ls_iterations) == (8, 4, 8, 4)
    assert scenes.scene_model(CFG)[0].opt.iterations == 100  # MuJoCo's default unless asked
    with pytest.raises(ValueError, match="SceneConfig.solver_iterations"):
        scenes.SceneConfig(solver_iterations=0)


def test_contacts_reproduce_the_support_relation(labelled):
    obj, lab, views, cams = labelled
    assert (np.asarray(obj.support) >= 0).any(), "the batch should contain at least one stack"
    for b in range(B):
        o = jax.tree.map(lambda x: x[b], obj)
        np.testing.assert_array_equal(np.asarray(lab.on[b]), np.asarray(scenes.intended_on(o)))


def test_table_carries_the_weight_of_each_stack(labelled):
    """Contact forces from MJX: the table's normal force under a chain = the chain's weight."""
    obj, lab, _, _ = labelled
    N = CFG.max_objects
    for b in range(B):
        sup, mass, ex = np.asarray(obj.support[b]), np.asarray(obj.mass[b]), np.asarray(obj.exists[b])
        for i in range(N):
            if ex[i] and sup[i] == scenes.TABLE_SUPPORT:
                chain = [i]
                while True:
                    above = [j for j in range(N) if ex[j] and sup[j] == chain[-1]]
                    if not above:
                        break
                    chain.append(above[0])
                w = 9.81 * mass[chain].sum()
                assert float(lab.normal_force_on[b, i, N]) == pytest.approx(w, rel=0.05)
    # no stack presses an object past its crush force (a steel block is never put on a foam puck)
    load = np.asarray(lab.normal_force_on)[:, :, :N].sum(1)  # [B, N]: force from objects resting on j
    assert (load < np.asarray(obj.crush_force)).all()


def test_settled_poses_stay_put_and_sdf_is_negative_inside(labelled):
    obj, lab, _, _ = labelled
    moved = np.abs(np.asarray(lab.objects.pos) - np.asarray(obj.pos)).max(-1)
    assert moved[np.asarray(obj.exists)].max() < 2e-3  # analytic stacking starts at rest
    for b in range(B):
        o = jax.tree.map(lambda x: x[b], lab.objects)
        d, n, union = sdf.scene_sdf(o, o.pos)
        assert (np.diag(np.asarray(d))[np.asarray(o.exists)] < 0).all()


def test_masks_partition_segmentation_and_cameras_are_labelled(labelled):
    obj, lab, views, cams = labelled
    masks, seg = np.asarray(views["masks"]), np.asarray(views["seg"])
    assert masks.shape == (B, 4, CFG.max_objects, 24, 24)
    assert (masks.sum(2) <= 1).all()
    np.testing.assert_array_equal(masks.any(2), seg >= render.OBJECT0)
    ex = np.asarray(obj.exists)
    assert not masks[~np.broadcast_to(ex[:, None, :], masks.shape[:3])].any(), "empty slots never appear"
    assert cams["K"].shape == (B, 4, 3, 3) and cams["T"].shape == (B, 4, 4, 4)


def test_materials_catalogue_and_colour_independence(labelled):
    obj, _, _, _ = labelled
    for name in ("steel", "wood", "rubber", "plastic", "foam", "glass", "egg"):
        m = materials.by_name(name)
        assert m.density > 0 and 0 < m.friction and 0 <= m.restitution <= 1 and m.crush_force > 0
    cat = materials.table()
    np.testing.assert_allclose(obj.mass, cat["density"][obj.material] * scenes.volume(obj.shape, obj.size), rtol=1e-5)
    # colour is drawn independently: a scene can hold two materials with any colours
    assert np.asarray(obj.colour).std() > 0.1

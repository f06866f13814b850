"""SDF, normals, cameras and the ray-cast renderer against hand-computed cases and mjx.ray."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjxlab.tasks.tabletop import physics, render, scenes, sdf


def test_sdf_hand_cases():
    box = jnp.array([0.1, 0.2, 0.3])
    assert float(sdf.sdf_local(sdf.BOX, box, jnp.array([0.4, 0.0, 0.0]))) == pytest.approx(0.3)
    assert float(sdf.sdf_local(sdf.BOX, box, jnp.array([0.0, 0.0, 0.0]))) == pytest.approx(-0.1)
    assert float(sdf.sdf_local(sdf.BOX, box, jnp.array([0.4, 0.6, 0.0]))) == pytest.approx(0.5)  # 3-4-5 corner
    assert float(sdf.sdf_local(sdf.SPHERE, jnp.array([0.5, 0, 0]), jnp.array([0.0, 2.0, 0.0]))) == pytest.approx(1.5)
    cyl = jnp.array([0.1, 0.2, 0.0])
    assert float(sdf.sdf_local(sdf.CYLINDER, cyl, jnp.array([0.0, 0.0, 0.5]))) == pytest.approx(0.3)
    assert float(sdf.sdf_local(sdf.CYLINDER, cyl, jnp.array([0.4, 0.0, 0.0]))) == pytest.approx(0.3)


def test_world_frame_and_normals():
    q = sdf.yaw_quat(jnp.pi / 2)  # box long axis x -> world y
    box, pos = jnp.array([0.3, 0.1, 0.1]), jnp.array([1.0, 0.0, 0.0])
    assert float(sdf.sdf_world(sdf.BOX, box, pos, q, jnp.array([1.0, 0.5, 0.0]))) == pytest.approx(0.2, abs=1e-6)
    n = sdf.normal_world(sdf.BOX, box, pos, q, jnp.array([1.0, 0.5, 0.0]))
    np.testing.assert_allclose(n, [0, 1, 0], atol=1e-6)
    x = jnp.array([0.3, -0.4, 1.2])
    n = sdf.normal_world(sdf.SPHERE, jnp.array([0.2, 0, 0]), jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), x)
    np.testing.assert_allclose(n, x / jnp.linalg.norm(x), atol=1e-6)  # a sphere's normal is radial
    # inside a box or cylinder the normal is finite and points out through the nearest face
    ident = jnp.array([1.0, 0, 0, 0])
    for shape, size, x, face in [(sdf.BOX, box, jnp.array([1.25, 0.0, 0.0]), [1, 0, 0]),
                                 (sdf.CYLINDER, jnp.array([0.05, 0.2, 0]), jnp.array([0.0, 0.0, -0.18]), [0, 0, -1])]:
        n = sdf.normal_world(shape, size, jnp.zeros(3), ident, x)
        np.testing.assert_allclose(n, face, atol=1e-6)


def _scene():
    one = lambda *v: jnp.asarray(v)
    return scenes.Objects(shape=one(sdf.BOX, sdf.SPHERE, sdf.CYLINDER), size=jnp.array([[0.04, 0.03, 0.02], [0.03, 0, 0], [0.03, 0.05, 0]]),
                          pos=jnp.array([[-0.1, 0.0, 0.02], [0.1, 0.05, 0.03], [0.0, 0.12, 0.05]]),
                          quat=jnp.stack([sdf.yaw_quat(0.4), sdf.yaw_quat(0.0), sdf.yaw_quat(1.0)]), exists=one(True, True, True),
                          material=one(0, 1, 2), colour=jnp.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
                          support=one(-1, -1, -1), mass=one(1.0, 1.0, 1.0), friction=one(0.5, 0.5, 0.5),
                          restitution=one(0.5, 0.5, 0.5), crush_force=one(1.0, 1.0, 1.0))


@pytest.fixture(scope="module")
def views():
    obj = _scene()
    cams = [render.named_camera(n, 40, 40) for n in render.NAMED_CAMERAS]
    cams.append(render.random_camera(jax.random.PRNGKey(3), 40, 40))
    return obj, cams, [jax.jit(render.render)(obj, c) for c in cams]


def test_cameras_are_rigid_and_see_the_objects(views):
    obj, cams, out = views
    for cam, (rgb, depth, seg) in zip(cams, out):
        R = np.asarray(cam.T[:3, :3])
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        assert (np.asarray(seg) >= render.OBJECT0).any()
        assert rgb.shape == (40, 40, 3) and float(rgb.min()) >= 0 and float(rgb.max()) <= 1


def test_backprojected_depth_lies_on_the_labelled_surface(views):
    """Depth + K + T + segmentation agree with the analytic SDF (every shape, every camera)."""
    obj, cams, out = views
    for cam, (rgb, depth, seg) in zip(cams, out):
        pts = np.asarray(render.backproject(depth, cam))
        seg = np.asarray(seg)
        for k in range(3):
            m = seg == render.OBJECT0 + k
            if m.any():
                d = jax.vmap(lambda x: sdf.sdf_world(obj.shape[k], obj.size[k], obj.pos[k], obj.quat[k], x))(jnp.asarray(pts[m]))
                assert float(jnp.abs(d).max()) < 1e-4
        table = seg == render.TABLE
        assert np.abs(pts[table][:, 2]).max() < 1e-4


def test_depth_matches_mjx_ray():
    """The CPU renderer's ray distances equal MuJoCo's own ray casters: mjx.ray for box, sphere
    and plane (mjx.ray has no cylinder), CPU MuJoCo's mj_ray for the cylinder.

    The model declares one material: mjx.ray reads `mat_rgba[geom_matid]` for every geom, which
    fails inside JAX (a gather from an empty array) when the model has no materials at all."""
    xml = """<mujoco><asset><material name="grey"/></asset><worldbody><geom type="plane" size="0 0 1"/>
      <body pos="-0.1 0 0.02" quat="0.9801 0 0 0.1987"><freejoint/><geom type="box" size="0.04 0.03 0.02"/></body>
      <body pos="0.1 0.05 0.03"><freejoint/><geom type="sphere" size="0.03"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    mx = mjx.put_model(m)
    md = mujoco.MjData(m)
    mujoco.mj_forward(m, md)  # geom poses from CPU MuJoCo
    d = mjx.put_data(m, md)
    obj = _scene()
    obj = obj.replace(exists=jnp.array([True, True, False]), quat=obj.quat.at[0].set(jnp.asarray(m.body_quat[1])))
    cam = render.named_camera("angle1", 16, 16)
    o, dirs = render.pixel_rays(cam)
    t_ours = jax.vmap(lambda oo, dd: render.cast(obj, oo, dd)[0])(o, dirs)
    t_mjx, _ = jax.jit(jax.vmap(lambda oo, dd: mjx.ray(mx, d, oo, dd)))(o, dirs)
    hit = np.asarray(t_mjx) > 0
    assert hit.mean() > 0.5
    np.testing.assert_allclose(np.asarray(t_ours)[hit], np.asarray(t_mjx)[hit], atol=1e-4)
    # the cylinder (yawed, standing on the table) against CPU MuJoCo's mj_ray
    cyl = obj.replace(exists=jnp.array([False, False, True]))
    mc = mujoco.MjModel.from_xml_string("""<mujoco><worldbody><geom type="plane" size="0 0 1"/>
      <body pos="0 0.12 0.05" euler="0 0 1" ><geom type="cylinder" size="0.03 0.05"/></body></worldbody></mujoco>""")
    dc = mujoco.MjData(mc)
    mujoco.mj_forward(mc, dc)
    cyl = cyl.replace(quat=cyl.quat.at[2].set(jnp.asarray(dc.xquat[1], jnp.float32)))
    cam = render.named_camera("front", 16, 16)
    o, dirs = render.pixel_rays(cam)
    t_ours = np.asarray(jax.vmap(lambda oo, dd: render.cast(cyl, oo, dd)[0])(o, dirs))
    gid = np.zeros(1, np.int32)
    t_cpu = np.array([mujoco.mj_ray(mc, dc, np.asarray(oo, float), np.asarray(dd, float), None, 1, -1, gid)
                      for oo, dd in zip(np.asarray(o), np.asarray(dirs))])
    hit = t_cpu > 0
    assert hit.mean() > 0.5
    np.testing.assert_allclose(t_ours[hit], t_cpu[hit], atol=1e-4)


def test_closed_forms_hand_cases():
    f_min, _ = physics.grasp_band(0.3, 0.6, 10.0)
    assert float(f_min) == pytest.approx(2.4525)  # the seed's mug: 2.45 N
    assert float(physics.grasp_band(1.0, 0.6, 10.0)[0]) == pytest.approx(8.175)
    assert float(physics.coulomb_displacement(2.0, 0.5, 5.0, 0.05)) == 0.0  # below mu m g = 9.81 N
    # above threshold: a = 1 m/s^2 for 1 s, then v = 1 m/s decelerating at mu g
    assert float(physics.coulomb_displacement(1.0, 0.5, 0.5 * 9.81 + 1.0, 1.0)) == pytest.approx(0.5 + 1 / (2 * 0.5 * 9.81), rel=1e-5)
    np.testing.assert_array_equal(physics.classify(jnp.array([1.0, 3.0, 12.0]), 2.0, 10.0), [0, 1, 2])

"""Analytic signed distance functions of the scene primitives, in local and world frames.

These are the ground truth the belief field (issue 6) is trained against, so they are exact
SDFs (negative inside, Euclidean distance outside), not just bounds. Shapes use MuJoCo's size
convention: box = half-extents (sx, sy, sz); sphere = (r, -, -); cylinder = (r, half-height, -)
with its axis along local z. Quaternions are MuJoCo's (w, x, y, z). Everything is a pure function
of arrays; batch with `jax.vmap` (see `scene_sdf`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

BOX, SPHERE, CYLINDER = 0, 1, 2
SHAPE_NAMES = ("box", "sphere", "cylinder")


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate vector v by unit quaternion q = (w, x, y, z)."""
    w, u = q[0], q[1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_to_mat(q: jax.Array) -> jax.Array:
    return jax.vmap(lambda e: quat_rotate(q, e), out_axes=1)(jnp.eye(3))


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def _outside_or_inside(q: jax.Array) -> jax.Array:
    """|max(q, 0)| outside, max(q) inside. The norm sees a safe vector inside (double `where`),
    so its gradient is finite everywhere and autodiff normals work inside the shape too."""
    is_outside = jnp.any(q > 0)
    safe = jnp.where(is_outside, jnp.maximum(q, 0.0), jnp.ones_like(q))
    return jnp.where(is_outside, jnp.linalg.norm(safe), jnp.max(q))


def sdf_box(size: jax.Array, p: jax.Array) -> jax.Array:
    q = jnp.abs(p) - size
    return _outside_or_inside(q)


def sdf_sphere(size: jax.Array, p: jax.Array) -> jax.Array:
    return jnp.linalg.norm(p) - size[0]


def sdf_cylinder(size: jax.Array, p: jax.Array) -> jax.Array:
    r2 = p[0] ** 2 + p[1] ** 2
    radius = jnp.where(r2 > 0, jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)), 0.0)  # finite gradient on the axis
    d = jnp.stack([radius - size[0], jnp.abs(p[2]) - size[1]])
    return _outside_or_inside(d)


def sdf_local(shape: jax.Array, size: jax.Array, p: jax.Array) -> jax.Array:
    """SDF of one primitive at local point p (3,). `shape` is BOX/SPHERE/CYLINDER (traced ok)."""
    return jax.lax.switch(shape, (sdf_box, sdf_sphere, sdf_cylinder), size, p)


def sdf_world(shape, size, pos, quat, x):
    """SDF at world point x of a primitive with world pose (pos, quat)."""
    return sdf_local(shape, size, quat_rotate(quat_conj(quat), x - pos))


def normal_local(shape, size, p):
    """Outward unit normal = normalised gradient of the SDF (autodiff, as the field will do)."""
    g = jax.grad(lambda y: sdf_local(shape, size, y))(p)
    return g / jnp.maximum(jnp.linalg.norm(g), 1e-12)


def normal_world(shape, size, pos, quat, x):
    g = jax.grad(lambda y: sdf_world(shape, size, pos, quat, y))(x)
    return g / jnp.maximum(jnp.linalg.norm(g), 1e-12)


def scene_sdf(objects, points: jax.Array):
    """Per-object SDFs and normals of a scene at world points.

    objects: a pytree with `shape [N]`, `size [N,3]`, `pos [N,3]`, `quat [N,4]`, `exists [N]`
    (e.g. `scenes.Scene`). points: [P,3]. Returns (sdf [N,P], normal [N,P,3], union [P]); the
    union is the min over existing objects (+inf where none exist), the scene's geometry.
    """
    per_obj = jax.vmap(  # objects
        jax.vmap(lambda s, z, p, q, x: (sdf_world(s, z, p, q, x), normal_world(s, z, p, q, x)),
                 in_axes=(None, None, None, None, 0)),  # points
        in_axes=(0, 0, 0, 0, None))
    d, n = per_obj(objects.shape, objects.size, objects.pos, objects.quat, points)
    union = jnp.min(jnp.where(objects.exists[:, None], d, jnp.inf), axis=0)
    return d, n, union

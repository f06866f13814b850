"""Cameras (K, T) and the CPU reference renderer: analytic ray casting of the scene primitives.

Why analytic: it is exact for boxes, spheres, cylinders and the table plane, it jits and vmaps
over pixels, cameras and scenes on any backend, and it gives a reference that a GPU batch
renderer (MJX/MuJoCo Warp) can be checked against pixel by pixel (`benchmarks/tabletop/`).
Depth agrees with `mjx.ray` where that supports the shape (box, sphere, plane; tested).

Conventions: camera frame is OpenCV's (x right, y down, z forward); `T` is the 4x4
camera-to-world transform (so a camera point p_c maps to world as R p_c + t); `K` the 3x3
pinhole intrinsics. Depth is the camera-frame z of the hit point (0 where nothing is hit).
Segmentation: 0 = background, 1 = table, 2 + k = object slot k. Lighting is a fixed directional
light plus ambient, no shadows, so pixel colour depends only on object colour, normal and view:
two objects of equal colour and shape look identical whatever their material.
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp

from mjxlab.tasks.tabletop import sdf as sdf_lib

BACKGROUND = 0
TABLE = 1
OBJECT0 = 2
NAMED_CAMERAS = ("front", "top", "angle1")
_LIGHT = jnp.array([0.3, -0.5, 0.8]) / jnp.linalg.norm(jnp.array([0.3, -0.5, 0.8]))
_SKY = jnp.array([0.75, 0.85, 0.95])


@flax.struct.dataclass
class Camera:
    K: jax.Array  # [3,3]
    T: jax.Array  # [4,4] camera-to-world
    width: int = flax.struct.field(pytree_node=False, default=64)
    height: int = flax.struct.field(pytree_node=False, default=64)


def intrinsics(width: int, height: int, fovy_deg: float) -> jax.Array:
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return jnp.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> jax.Array:
    """Camera-to-world T for a camera at `eye` looking at `target` (OpenCV axes)."""
    eye, target, up = jnp.asarray(eye, float), jnp.asarray(target, float), jnp.asarray(up, float)
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.maximum(jnp.linalg.norm(x), 1e-9)
    y = jnp.cross(z, x)
    T = jnp.eye(4).at[:3, 0].set(x).at[:3, 1].set(y).at[:3, 2].set(z).at[:3, 3].set(eye)
    return T


def named_camera(name: str, width: int = 64, height: int = 64, fovy_deg: float = 45.0,
                 target=(0.0, 0.0, 0.03)) -> Camera:
    """The three fixed views of the seed's benchmark: front (train), top and angle1 (held out)."""
    eyes = {"front": ((0.0, -0.75, 0.35), (0, 0, 1)),
            "top": ((0.0, 0.0, 0.85), (0, 1, 0)),
            "angle1": ((0.55, -0.5, 0.45), (0, 0, 1))}
    if name not in eyes:
        raise KeyError(f"unknown camera {name!r}; named cameras: {', '.join(NAMED_CAMERAS)}")
    eye, up = eyes[name]
    return Camera(intrinsics(width, height, fovy_deg), look_at(eye, target, up), width, height)


def random_camera(key: jax.Array, width: int = 64, height: int = 64, fovy_deg: float = 45.0,
                  distance=(0.7, 1.1), elevation_deg=(20.0, 70.0)) -> Camera:
    """A camera on a spherical shell around the table centre, looking at it (jit/vmap-able)."""
    ka, ke, kd = jax.random.split(key, 3)
    az = jax.random.uniform(ka, (), minval=0.0, maxval=2 * jnp.pi)
    el = jnp.radians(jax.random.uniform(ke, (), minval=elevation_deg[0], maxval=elevation_deg[1]))
    r = jax.random.uniform(kd, (), minval=distance[0], maxval=distance[1])
    target = jnp.array([0.0, 0.0, 0.03])
    eye = target + r * jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
    return Camera(intrinsics(width, height, fovy_deg), look_at(eye, target), width, height)


def pixel_rays(cam: Camera):
    """World-frame ray origins and unit directions for every pixel centre, [H*W,3] each."""
    v, u = jnp.meshgrid(jnp.arange(cam.height) + 0.5, jnp.arange(cam.width) + 0.5, indexing="ij")
    pix = jnp.stack([u.ravel(), v.ravel(), jnp.ones(u.size)], -1)
    d_cam = pix @ jnp.linalg.inv(cam.K).T
    d_world = d_cam @ cam.T[:3, :3].T
    d_world = d_world / jnp.linalg.norm(d_world, axis=-1, keepdims=True)
    return jnp.broadcast_to(cam.T[:3, 3], d_world.shape), d_world


def _ray_box(size, o, d):
    inv = 1.0 / jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)
    t1, t2 = (-size - o) * inv, (size - o) * inv
    tmin, tmax = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    tn, tf = jnp.max(tmin), jnp.min(tmax)
    hit = (tn <= tf) & (tn > 1e-6)
    axis = jnp.argmax(tmin)
    n = -jnp.sign(d) * (jnp.arange(3) == axis)
    return jnp.where(hit, tn, jnp.inf), n


def _ray_sphere(size, o, d):
    b = jnp.dot(o, d)
    c = jnp.dot(o, o) - size[0] ** 2
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    hit = (disc >= 0) & (t > 1e-6)
    p = o + t * d
    return jnp.where(hit, t, jnp.inf), p / size[0]


def _ray_cylinder(size, o, d):
    r, h = size[0], size[1]
    a = d[0] ** 2 + d[1] ** 2
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - a * c
    ts = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-12)
    zs = o[2] + ts * d[2]
    side_ok = (disc >= 0) & (a > 1e-12) & (ts > 1e-6) & (jnp.abs(zs) <= h)
    t_side = jnp.where(side_ok, ts, jnp.inf)
    dz = jnp.where(jnp.abs(d[2]) < 1e-12, 1e-12, d[2])
    tc = jnp.where(d[2] < 0, (h - o[2]) / dz, (-h - o[2]) / dz)  # the cap facing the ray
    pc = o + tc * d
    cap_ok = (tc > 1e-6) & (pc[0] ** 2 + pc[1] ** 2 <= r * r)
    t_cap = jnp.where(cap_ok, tc, jnp.inf)
    ps = o + ts * d
    n_side = jnp.array([ps[0], ps[1], 0.0]) / r
    n_cap = jnp.array([0.0, 0.0, -jnp.sign(dz)])
    use_cap = t_cap < t_side
    return jnp.minimum(t_side, t_cap), jnp.where(use_cap, n_cap, n_side)


def ray_primitive(shape, size, pos, quat, o, d):
    """Distance along the world ray (o, d) to a primitive, and the world normal there."""
    qi = sdf_lib.quat_conj(quat)
    ol, dl = sdf_lib.quat_rotate(qi, o - pos), sdf_lib.quat_rotate(qi, d)
    t, n = jax.lax.switch(shape, (_ray_box, _ray_sphere, _ray_cylinder), size, ol, dl)
    return t, sdf_lib.quat_rotate(quat, n)


def _checker(p):
    k = (jnp.floor(p[0] / 0.1) + jnp.floor(p[1] / 0.1)) % 2
    return jnp.where(k > 0, 0.55, 0.45) * jnp.array([1.0, 0.95, 0.85])


def cast(objects, o, d, table_z: float = 0.0):
    """Ray-cast one ray against the table plane and all existing objects: (t, seg, rgb).

    The objects are visited one at a time, keeping the nearest hit so far (a z-buffer over
    objects): the batch holds a few numbers per ray, not per ray and object, which is what
    lets thousands of scenes render in one batch."""
    def nearest(near, k):
        t_near, n_near, k_near = near
        t_k, n_k = ray_primitive(objects.shape[k], objects.size[k], objects.pos[k], objects.quat[k], o, d)
        nearer = objects.exists[k] & (t_k < t_near)  # strict: on a tie the lower slot stays, as argmin would keep it
        return (jnp.where(nearer, t_k, t_near), jnp.where(nearer, n_k, n_near), jnp.where(nearer, k, k_near)), None

    (t_near, n_near, k_near), _ = jax.lax.scan(nearest, (jnp.inf, jnp.zeros(3), 0), jnp.arange(objects.shape.shape[0]))
    tz = jnp.where(d[2] < -1e-9, (table_z - o[2]) / jnp.where(d[2] < -1e-9, d[2], -1.0), jnp.inf)
    tz = jnp.where(tz > 1e-6, tz, jnp.inf)
    obj_first = t_near < tz
    t = jnp.minimum(t_near, tz)
    hit = jnp.isfinite(t)
    seg = jnp.where(~hit, BACKGROUND, jnp.where(obj_first, OBJECT0 + k_near, TABLE))
    normal = jnp.where(obj_first, n_near, jnp.array([0.0, 0.0, 1.0]))
    base = jnp.where(obj_first, objects.colour[k_near], _checker(o + jnp.where(hit, t, 0.0) * d))
    shade = 0.35 + 0.65 * jnp.maximum(jnp.dot(normal, _LIGHT), 0.0)
    rgb = jnp.where(hit, base * shade, _SKY)
    return jnp.where(hit, t, 0.0), seg, rgb


def render(objects, cam: Camera):
    """RGB [H,W,3] in [0,1], depth [H,W] (camera z, metres, 0 = no hit), segmentation [H,W]."""
    o, d = pixel_rays(cam)
    t, seg, rgb = jax.vmap(cast, in_axes=(None, 0, 0))(objects, o, d)
    fwd = cam.T[:3, 2]
    depth = t * (d @ fwd)
    H, W = cam.height, cam.width
    return rgb.reshape(H, W, 3), depth.reshape(H, W), seg.reshape(H, W).astype(jnp.int32)


def backproject(depth: jax.Array, cam: Camera) -> jax.Array:
    """World points [H,W,3] of every pixel from depth with K and T (the structured branch's r(O))."""
    v, u = jnp.meshgrid(jnp.arange(cam.height) + 0.5, jnp.arange(cam.width) + 0.5, indexing="ij")
    pix = jnp.stack([u, v, jnp.ones_like(u)], -1)
    p_cam = (pix @ jnp.linalg.inv(cam.K).T) * depth[..., None]
    return p_cam @ cam.T[:3, :3].T + cam.T[:3, 3]


def segment_centroid(depth, seg, cam: Camera, label: int):
    """Mean world position of the visible surface of one segment, and its pixel count."""
    pts = backproject(depth, cam)
    m = (seg == label).astype(depth.dtype)
    n = m.sum()
    return (pts * m[..., None]).sum((0, 1)) / jnp.maximum(n, 1.0), n

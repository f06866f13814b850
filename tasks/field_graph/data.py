"""Labelled tabletop scenes for the three-model pipeline, generated on the fly under jit + vmap.

A `SceneBatch` is what every phase trains on: ground-truth objects (poses, shapes, materials),
the object-object contact table, and RGB + per-object masks from the three named cameras
(`front`, `top`, `angle1`). Two label sources share the scene generator and the renderer:

* `mjx` (the default): `tabletop.scenes.make_labeller` settles every scene in MJX and reads the
  contacts from the solver. Its compilation costs ~80 s on a 2-core CPU (fine on a GPU run,
  too slow for a 2-minute CPU preset);
* `generator`: the generator's own support tree (`scenes.intended_on`) as the contact table and
  the generated poses. `tests/tabletop/test_scenes.py` checks that MJX reproduces this relation
  exactly and moves settled objects < 2 mm, so it is the same ground truth up to that creep, at a
  compile cost of seconds. The CPU presets use it.

Hard negatives (`swap_materials`) change every object's material and keep geometry and colour:
the images are identical by construction (the renderer never reads materials).
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp

from mjxlab.config import ConfigError
from mjxlab.tasks.tabletop import materials as mat_lib
from mjxlab.tasks.tabletop import render as render_lib
from mjxlab.tasks.tabletop import scenes as scenes_lib
from mjxlab.tasks.tabletop import sdf as sdf_lib

LABEL_SOURCES = ("mjx", "generator")
VIEWS = render_lib.NAMED_CAMERAS  # every scene is rendered from these, in this order
LOG_DENSITY_CENTRE = 7.0  # ln(1100 kg/m^3): centres the physics features of the catalogue


@dataclasses.dataclass(frozen=True)
class SceneDataConfig:
    max_objects: int = 8
    min_objects: int = 1
    image_size: int = 256  # square images, the seed's 256x256
    labels: str = "mjx"  # mjx | generator (see module docstring)
    settle_steps: int = 60
    stack_prob: float = 0.5


def check(cfg: SceneDataConfig) -> None:
    if cfg.labels not in LABEL_SOURCES:
        raise ConfigError(f"scenes.labels={cfg.labels!r}; use one of {', '.join(LABEL_SOURCES)}")
    if not 1 <= cfg.min_objects <= cfg.max_objects <= 8:
        raise ConfigError(f"scenes.min_objects/max_objects = {cfg.min_objects}/{cfg.max_objects}: need "
                          "1 <= min_objects <= max_objects <= 8 (the tabletop generator has 9 table cells and "
                          "the scene text writes the count as one digit)")


def scene_config(cfg: SceneDataConfig) -> scenes_lib.SceneConfig:
    return scenes_lib.SceneConfig(max_objects=cfg.max_objects, min_objects=cfg.min_objects,
                                  settle_steps=cfg.settle_steps, stack_prob=cfg.stack_prob)


@flax.struct.dataclass
class SceneBatch:
    """One labelled scene (vmapped: a leading batch axis on every leaf)."""
    objects: scenes_lib.Objects  # ground truth after settling (poses, shapes, materials), [N, ...]
    contacts: jax.Array  # [N, N] bool, symmetric, object-object only (the table is not a slot)
    rgb: jax.Array  # [V, H, W, 3] in [0, 1], one image per named camera
    masks: jax.Array  # [V, N, H, W] bool, masks[v, k] = pixels of object slot k in view v


def contacts_from_pairs(pair: jax.Array, active: jax.Array, n: int) -> jax.Array:
    """[C,2] contact pairs (slot ids, -1 = table) -> symmetric [N,N] object-object table."""
    a, b = pair[:, 0], pair[:, 1]
    ok = active & (a >= 0) & (b >= 0) & (a != b)
    table = jnp.zeros((n, n), bool).at[jnp.maximum(a, 0), jnp.maximum(b, 0)].max(ok)
    return table | table.T


def contacts_from_support(obj: scenes_lib.Objects) -> jax.Array:
    """The generator's support tree as a symmetric object-object contact table."""
    n = obj.shape.shape[0]
    on = scenes_lib.intended_on(obj)[:, :n]
    return on | on.T


def make_label_fn(cfg: SceneDataConfig):
    """key -> SceneBatch for one scene (pure; vmap/jit it)."""
    check(cfg)
    scfg = scene_config(cfg)
    size = cfg.image_size
    if cfg.labels == "mjx":
        labeller = scenes_lib.make_labeller(scfg, size, size, n_random_cameras=0)

        def label(key):
            _, labels, views, _ = labeller(key)
            contacts = contacts_from_pairs(labels.contact_pair, labels.contact_active, cfg.max_objects)
            return SceneBatch(labels.objects, contacts, views["rgb"], views["masks"])
    else:
        cams = [render_lib.named_camera(name, size, size) for name in VIEWS]

        def label(key):
            obj = scenes_lib.sample_objects(jax.random.split(key)[0], scfg)  # same split as make_labeller
            views = scenes_lib.render_views(obj, cams)
            return SceneBatch(obj, contacts_from_support(obj), views["rgb"], views["masks"])

    return label


@functools.lru_cache(maxsize=4)
def make_sampler(cfg: SceneDataConfig, batch_size: int):
    """key -> SceneBatch of `batch_size` fresh scenes, one jitted program (cached per config and
    batch size, so every phase, the evaluation and the tests in one process share a compilation)."""
    label = jax.vmap(make_label_fn(cfg))
    return jax.jit(lambda key: label(jax.random.split(key, batch_size)))


def make_step_sampler(cfg: SceneDataConfig, batch_size: int, data_key: jax.Array, pool: int = 0):
    """step -> the SceneBatch of training step `step`, drawn from `data_key`.

    pool = 0: fresh scenes each step. pool = N (a multiple of batch_size): N scenes labelled in
    one batch and served batch_size at a time, each once, then N new ones. Why: a labelled batch
    costs the settle's sequence of MJX steps almost whatever its size, so one large batch serves
    many steps for the price of one. The step alone names its scenes, so a resumed run draws the
    same ones."""
    if pool == 0:
        sample = make_sampler(cfg, batch_size)
        return lambda step: sample(jax.random.fold_in(data_key, step))
    if pool < batch_size or pool % batch_size:
        raise ConfigError(f"train.scene_pool={pool}: use 0 (fresh scenes each step) or a multiple of "
                          f"train.batch_size ({batch_size}), e.g. {batch_size * 32}")
    label_pool = make_sampler(cfg, pool)
    pool_key = jax.random.fold_in(data_key, POOL_KEY)
    steps_per_pool = pool // batch_size
    held = {}  # the current pool: {its index: SceneBatch}

    def sample(step):
        index, offset = divmod(int(step), steps_per_pool)
        if index not in held:
            held.clear()
            held[index] = label_pool(jax.random.fold_in(pool_key, index))
        return jax.tree.map(lambda x: x[offset * batch_size:(offset + 1) * batch_size], held[index])

    return sample


POOL_KEY = 0x9001  # folds the pool keys away from the fresh-scene keys of the same step numbers


# ----------------------------------------------------------------------------- physics labels


def with_materials(obj: scenes_lib.Objects, material: jax.Array) -> scenes_lib.Objects:
    """The same objects (shape, size, pose, colour) made of other materials."""
    cat = mat_lib.table()
    mass = cat["density"][material] * scenes_lib.volume(obj.shape, obj.size)
    return obj.replace(material=material, mass=mass, friction=cat["friction"][material],
                       restitution=cat["restitution"][material], crush_force=cat["crush_force"][material])


def swap_materials(key: jax.Array, obj: scenes_lib.Objects) -> scenes_lib.Objects:
    """A hard negative: every object gets a different material (uniform over the others); the
    geometry and colours, hence every rendered image, stay identical. Any leading batch axes."""
    n_mat = len(mat_lib.CATALOGUE)
    offset = 1 + jnp.floor(jax.random.uniform(key, (obj.material.size,)) * (n_mat - 1)).astype(jnp.int32)
    return with_materials(obj, (obj.material + offset.reshape(obj.material.shape)) % n_mat)


def physics_features(obj: scenes_lib.Objects) -> jax.Array:
    """Per-object material beliefs [N, 2]: (ln density - centre) / 2, friction. What an
    interaction-calibrated posterior (experiment B's push likelihood) would report per object."""
    density = mat_lib.table()["density"][obj.material]
    return jnp.stack([(jnp.log(density) - LOG_DENSITY_CENTRE) / 2.0, obj.friction], -1)


def probe_targets(obj: scenes_lib.Objects) -> jax.Array:
    """Scene-level physics [2] for the linear probe: mean log10 mass (kg) and mean friction of
    the existing objects."""
    w = obj.exists.astype(jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    return jnp.stack([(w * jnp.log10(obj.mass)).sum() / n, (w * obj.friction).sum() / n])


# ----------------------------------------------------------------------------- SDF supervision


def bounding_half_extent(shape: jax.Array, size: jax.Array) -> jax.Array:
    """Half extents [..., 3] of a primitive's local bounding box (MuJoCo size convention)."""
    box = size
    sphere = jnp.stack([size[..., 0]] * 3, -1)
    cyl = jnp.stack([size[..., 0], size[..., 0], size[..., 1]], -1)
    return jnp.where((shape == sdf_lib.BOX)[..., None], box, jnp.where((shape == sdf_lib.SPHERE)[..., None], sphere, cyl))


def surface_points(u: jax.Array, g: jax.Array, shape: jax.Array, size: jax.Array) -> jax.Array:
    """Points on a primitive's surface (local frame) from uniform u [n, 5] in [0, 1) and normal
    g [n, 3] draws, analytically (sdf.normal_local has NaN gradients inside a box, so points are
    not projected along it). One pair of draws serves all three shapes: fewer RNG ops to compile."""
    sym = 2.0 * u - 1.0
    sign = jnp.where(sym[:, 0] > 0, 1.0, -1.0)
    # box: a face chosen in proportion to its area, uniform on it
    areas = jnp.stack([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    edges = jnp.cumsum(areas) / jnp.maximum(areas.sum(), 1e-12)
    axis = (u[:, 1:2] > edges[0]).astype(jnp.int32) + (u[:, 1:2] > edges[1]).astype(jnp.int32)
    box = jnp.where(jnp.arange(3)[None] == axis, sign[:, None], sym[:, 2:5]) * size
    # sphere: a uniform direction
    sphere = size[0] * g / jnp.maximum(jnp.linalg.norm(g, axis=-1, keepdims=True), 1e-9)
    # cylinder: side or a cap in proportion to their areas (2 pi r 2h : 2 pi r^2)
    r, h = size[0], size[1]
    theta = jnp.pi * sym[:, 2]
    on_side = u[:, 1] < (2 * h) / (2 * h + r)
    rad = jnp.where(on_side, r, r * jnp.sqrt(u[:, 3]))
    z = jnp.where(on_side, h * sym[:, 4], h * sign)
    cyl = jnp.stack([rad * jnp.cos(theta), rad * jnp.sin(theta), z], -1)
    return jnp.where(shape == sdf_lib.BOX, box, jnp.where(shape == sdf_lib.SPHERE, sphere, cyl))


def sdf_samples(key: jax.Array, shape: jax.Array, size: jax.Array, n_points: int, margin: float = 0.02):
    """Points in one object's local frame and their exact SDF: half uniform in the bounding box
    grown by `margin`, half on the surface jittered by 3 mm, so the loss sees the inside, the
    outside and the zero level set. Returns points [P,3] (m, local frame) and sdf [P] (m)."""
    k_u, k_g = jax.random.split(key)
    n_near = n_points // 2
    n_uniform = n_points - n_near
    u = jax.random.uniform(k_u, (n_uniform * 3 + n_near * 5,))
    g = jax.random.normal(k_g, (n_near * 6,))
    ext = bounding_half_extent(shape, size)
    uniform = (2.0 * u[: n_uniform * 3].reshape(n_uniform, 3) - 1.0) * (ext + margin)
    surface = surface_points(u[n_uniform * 3:].reshape(n_near, 5), g[: n_near * 3].reshape(n_near, 3), shape, size)
    near = surface + 0.003 * g[n_near * 3:].reshape(n_near, 3)
    points = jnp.concatenate([uniform, near])
    return points, jax.vmap(lambda p: sdf_lib.sdf_local(shape, size, p))(points)

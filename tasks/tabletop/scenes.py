"""The tabletop scene family: sampled, simulated and labelled thousands wide under jit/vmap.

A scene is a table (the plane z = 0) and up to `max_objects` object slots; slot k exists when
k < n. Each object is a box, sphere or cylinder with sampled size, yaw, material (from
`materials.CATALOGUE`) and a colour drawn independently of the material, so appearance can hide
physics. Objects are stacked at random into support chains (mug on plate on table).

Ground truth (`label_scene`) comes from two places: the generator (poses, existence, shapes,
materials, the intended support tree) and MJX after settling (final poses, contact pairs,
contact forces, and the "on" relation derived from those contacts). Issue 6's encoder and belief
field consume `Objects` + `Labels` + the camera images as they are.

MJX limitation: its JAX collision table has no box-cylinder function, so box and cylinder
geoms never collide here (contype/conaffinity bits); the generator therefore only stacks box on
box, cylinder on cylinder and spheres on either, and keeps table footprints apart.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjxlab.tasks.tabletop import materials as mat_lib
from mjxlab.tasks.tabletop import mjx_fixes
from mjxlab.tasks.tabletop.physics import check_solver_caps
from mjxlab.tasks.tabletop import render as render_lib
from mjxlab.tasks.tabletop import sdf as sdf_lib

G = 9.81
TABLE_SUPPORT = -1  # support index meaning "on the table"
NO_SUPPORT = -2  # the slot is empty


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    max_objects: int = 8
    min_objects: int = 1
    stack_prob: float = 0.5
    cell: float = 0.16  # table footprint grid spacing (m), 3x3 cells
    box_half: tuple[float, float] = (0.02, 0.045)
    sphere_radius: tuple[float, float] = (0.02, 0.04)
    cyl_radius: tuple[float, float] = (0.02, 0.05)
    cyl_half_height: tuple[float, float] = (0.008, 0.045)
    materials: tuple[str, ...] = mat_lib.NAMES
    timestep: float = 0.004
    settle_steps: int = 60
    contact_tol: float = 1e-3  # a contact counts when penetration > -tol and normal force > 0
    # MJX constraint solver caps (opt.iterations / opt.ls_iterations; MuJoCo's defaults): the
    # settle steps are bound by the solver's loops (benchmarks/tabletop/solver_caps.py)
    solver_iterations: int = 100
    solver_ls_iterations: int = 50

    def __post_init__(self) -> None:
        check_solver_caps("SceneConfig", self.solver_iterations, self.solver_ls_iterations)


@flax.struct.dataclass
class Objects:
    """Per-slot object state, all [N, ...]; a pytree that vmaps over scenes."""
    shape: jax.Array  # int32, sdf.BOX/SPHERE/CYLINDER
    size: jax.Array  # [N,3] MuJoCo size convention
    pos: jax.Array  # [N,3] world
    quat: jax.Array  # [N,4] world (w,x,y,z)
    exists: jax.Array  # bool
    material: jax.Array  # int32 index into materials.CATALOGUE
    colour: jax.Array  # [N,3] in [0,1], independent of material
    support: jax.Array  # int32: parent slot, TABLE_SUPPORT, or NO_SUPPORT (empty slot)
    mass: jax.Array
    friction: jax.Array
    restitution: jax.Array
    crush_force: jax.Array


@flax.struct.dataclass
class Labels:
    """What MJX says about a settled scene."""
    objects: Objects  # poses after settling
    contact_pair: jax.Array  # [C,2] slot ids (-1 = table), -2 for unused rows
    contact_pos: jax.Array  # [C,3]
    contact_normal: jax.Array  # [C,3] world, from pair[0] towards pair[1]
    contact_force: jax.Array  # [C,3] (normal, tangent1, tangent2) in the contact frame, N
    contact_active: jax.Array  # [C] bool
    on: jax.Array  # [N, N+1] bool: on[i, j] = i rests on j (last column = table), from contacts
    normal_force_on: jax.Array  # [N, N+1] summed normal force of those contacts (N)


def half_height(shape, size):
    return jnp.where(shape == sdf_lib.SPHERE, size[..., 0], jnp.where(shape == sdf_lib.BOX, size[..., 2], size[..., 1]))


def volume(shape, size):
    box = 8 * size[..., 0] * size[..., 1] * size[..., 2]
    sph = 4 / 3 * jnp.pi * size[..., 0] ** 3
    cyl = jnp.pi * size[..., 0] ** 2 * 2 * size[..., 1]
    return jnp.where(shape == sdf_lib.BOX, box, jnp.where(shape == sdf_lib.SPHERE, sph, cyl))


def inertia(shape, size, mass):
    """Principal moments of inertia of the solid primitive (why: MJX needs them per scene)."""
    sx, sy, sz = size[..., 0], size[..., 1], size[..., 2]
    box = mass[..., None] / 3 * jnp.stack([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2], -1)
    sph = (0.4 * mass * sx**2)[..., None] * jnp.ones(3)
    r, h = sx, sy
    cyl = jnp.stack([mass * (3 * r**2 + (2 * h) ** 2) / 12, mass * (3 * r**2 + (2 * h) ** 2) / 12, 0.5 * mass * r**2], -1)
    return jnp.where((shape == sdf_lib.BOX)[..., None], box, jnp.where((shape == sdf_lib.SPHERE)[..., None], sph, cyl))


def _compatible(parent_shape, child_shape):
    """Stacking rules MJX can simulate (no box-cylinder contacts) and that are stable."""
    same = (parent_shape == child_shape) & (parent_shape != sdf_lib.SPHERE)
    sphere_on_flat = (child_shape == sdf_lib.SPHERE) & (parent_shape != sdf_lib.SPHERE)
    return same | sphere_on_flat


def sample_objects(key: jax.Array, cfg: SceneConfig) -> Objects:
    """One random scene (jit/vmap over keys). Python loop over slots: N <= 8, unrolled once."""
    N = cfg.max_objects
    ks = jax.random.split(key, 12)
    n = jax.random.randint(ks[0], (), cfg.min_objects, N + 1)
    exists = jnp.arange(N) < n
    shape = jax.random.randint(ks[1], (N,), 0, 3)
    u = jax.random.uniform(ks[2], (N, 3))
    lerp = lambda lo_hi, x: lo_hi[0] + (lo_hi[1] - lo_hi[0]) * x
    box = lerp(cfg.box_half, u)
    sph = jnp.stack([lerp(cfg.sphere_radius, u[:, 0]), 0 * u[:, 0], 0 * u[:, 0]], -1)
    cyl = jnp.stack([lerp(cfg.cyl_radius, u[:, 0]), lerp(cfg.cyl_half_height, u[:, 1]), 0 * u[:, 0]], -1)
    size = jnp.where((shape == 0)[:, None], box, jnp.where((shape == 1)[:, None], sph, cyl))
    yaw = jax.random.uniform(ks[3], (N,), minval=-jnp.pi, maxval=jnp.pi)
    mat_ids = jnp.array([mat_lib.index(m) for m in cfg.materials])
    material = mat_ids[jax.random.randint(ks[4], (N,), 0, len(cfg.materials))]
    colour = jax.random.uniform(ks[5], (N, 3), minval=0.1, maxval=0.95)
    stack_coin = jax.random.uniform(ks[6], (N,)) < cfg.stack_prob
    scores = jax.random.uniform(ks[7], (N, N))
    cells = jax.random.permutation(ks[8], 9)
    jitter = jax.random.uniform(ks[9], (N, 2), minval=-0.01, maxval=0.01)
    cell_xy = jnp.stack([(cells % 3 - 1) * cfg.cell, (cells // 3 - 1) * cfg.cell], -1)

    support = jnp.full((N,), NO_SUPPORT)
    pos = jnp.zeros((N, 3))
    has_child = jnp.zeros((N,), bool)
    cat = mat_lib.table()
    crush = cat["crush_force"][material]
    load = jnp.zeros((N,))  # weight (N) resting on each object through its stack
    below = jnp.eye(N, dtype=bool)  # below[j, a]: a is j or under j in j's stack
    next_cell = 0
    for k in range(N):
        # a stack never loads an object past its crush force (no steel block on a foam puck);
        # the child's unclamped size bounds its weight
        w_max = G * cat["density"][material[k]] * volume(shape[k], size[k])
        holds = ~jnp.any(below & (load[None, :] + w_max >= crush[None, :]), axis=1)
        cand = (jnp.arange(N) < k) & exists & ~has_child & _compatible(shape, shape[k]) & holds
        j = jnp.argmax(jnp.where(cand, scores[k], -1.0))
        stacked = stack_coin[k] & cand.any() & exists[k]
        # the child must fit on the parent's top face
        fit = jnp.where(shape[j] == sdf_lib.BOX, jnp.minimum(size[j, 0], size[j, 1]), size[j, 0]) * 0.9
        child = size[k]
        child = jnp.where(stacked & (shape[k] == sdf_lib.BOX), child.at[:2].set(jnp.minimum(child[:2], fit)), child)
        child = jnp.where(stacked & (shape[k] != sdf_lib.BOX), child.at[0].set(jnp.minimum(child[0], fit)), child)
        size = size.at[k].set(child)
        yaw = yaw.at[k].set(jnp.where(stacked, yaw[j], yaw[k]))
        hk = half_height(shape[k], size[k])
        top = pos[j, 2] + half_height(shape[j], size[j])
        on_table_xy = cell_xy[jnp.minimum(next_cell, 8)] + jitter[k]
        parked = jnp.array([2.0 + 0.3 * k, 2.0])
        xy = jnp.where(stacked, pos[j, :2], jnp.where(exists[k], on_table_xy, parked))
        z = jnp.where(stacked, top + hk, hk)
        pos = pos.at[k].set(jnp.concatenate([xy, z[None]]))
        support = support.at[k].set(jnp.where(~exists[k], NO_SUPPORT, jnp.where(stacked, j, TABLE_SUPPORT)))
        has_child = jnp.where(stacked, has_child.at[j].set(True), has_child)
        w_k = G * cat["density"][material[k]] * volume(shape[k], size[k])
        load = jnp.where(stacked, load + w_k * below[j], load)
        below = jnp.where(stacked, below.at[k].set(below[j] | (jnp.arange(N) == k)), below)
        next_cell = next_cell + jnp.where(stacked | ~exists[k], 0, 1)
    quat = jax.vmap(sdf_lib.yaw_quat)(yaw)
    mass = cat["density"][material] * volume(shape, size)
    return Objects(shape=shape, size=size, pos=pos, quat=quat, exists=exists, material=material,
                   colour=colour, support=support, mass=mass, friction=cat["friction"][material],
                   restitution=cat["restitution"][material], crush_force=cat["crush_force"][material])


# ----------------------------------------------------------------------------- MJX model

_BITS = {sdf_lib.BOX: (1, 3), sdf_lib.SPHERE: (2, 7), sdf_lib.CYLINDER: (4, 6)}  # (contype, conaffinity)


def scene_xml(cfg: SceneConfig) -> str:
    """One body per slot with a box, a sphere and a cylinder geom; the unused two are shrunk."""
    bodies = []
    for k in range(cfg.max_objects):
        geoms = "".join(
            f'<geom name="o{k}_{nm}" type="{nm}" size="{sz}" contype="{_BITS[t][0]}" conaffinity="{_BITS[t][1]}" friction="0.5 0.005 0.0001"/>'
            for t, nm, sz in ((0, "box", "0.03 0.03 0.03"), (1, "sphere", "0.03"), (2, "cylinder", "0.03 0.03")))
        bodies.append(f'<body name="o{k}" pos="{2 + 0.3 * k} 2 0.1"><freejoint/>{geoms}</body>')
    return f"""<mujoco model="tabletop">
  <option timestep="{cfg.timestep}" cone="elliptic" iterations="{cfg.solver_iterations}" ls_iterations="{cfg.solver_ls_iterations}"/>
  <custom><numeric name="max_contact_points" data="{8 * cfg.max_objects}"/>
          <numeric name="max_geom_pairs" data="{2 * cfg.max_objects}"/></custom>
  <worldbody><geom name="table" type="plane" size="0 0 1" contype="7" conaffinity="7" friction="0.01 0.005 0.0001"/>
  {''.join(bodies)}</worldbody></mujoco>"""


@functools.lru_cache(maxsize=8)
def scene_model(cfg: SceneConfig) -> tuple[mujoco.MjModel, mjx.Model]:
    m = mujoco.MjModel.from_xml_string(scene_xml(cfg))
    return m, mjx.put_model(m)


_TINY = 1e-3


def apply_objects(mx: mjx.Model, obj: Objects) -> mjx.Model:
    """Write one scene's sizes, masses, inertias and frictions into the (shared) MJX model."""
    N = obj.shape.shape[0]
    gsize, grb, gfr = mx.geom_size, mx.geom_rbound, mx.geom_friction
    for k in range(N):
        for t in range(3):
            g = 1 + 3 * k + t
            active = obj.shape[k] == t
            sz = jnp.where(active, obj.size[k], _TINY)
            rb = jnp.where(t == 0, jnp.linalg.norm(sz), jnp.where(t == 1, sz[0], jnp.sqrt(sz[0] ** 2 + sz[1] ** 2)))
            gsize, grb = gsize.at[g].set(sz), grb.at[g].set(rb)
            gfr = gfr.at[g, 0].set(obj.friction[k])
    mass = obj.mass  # parked (non-existent) slots still simulate, far away on the plane
    I = inertia(obj.shape, obj.size, obj.mass)
    return mx.replace(geom_size=gsize, geom_rbound=grb, geom_friction=gfr,
                      body_mass=mx.body_mass.at[1:].set(mass),
                      body_inertia=mx.body_inertia.at[1:].set(I),
                      body_ipos=mx.body_ipos.at[1:].set(0.0),
                      **invweight0(mx, mass, I))


def invweight0(mx: mjx.Model, mass, inertia_) -> dict:
    """body/dof_invweight0 of free bodies 1.. with these masses and principal inertias.

    Why: MuJoCo scales each contact's regulariser R (its softness) by the inverse weights it
    computed at compile time. Replacing body_mass alone keeps the compiled model's weights (here
    ~0.5 kg per slot), so a 1.3 g foam object got contacts ~400x too stiff relative to its real
    mass and chattered/flipped, and a 1 kg steel block got them 2x too soft. For a free body
    MuJoCo's values are 1/m (translation) and mean(1/I) (rotation)."""
    t = 1.0 / mass
    r = jnp.mean(1.0 / inertia_, axis=-1)
    body = mx.body_invweight0.at[1:].set(jnp.stack([t, r], -1))
    dof = mx.dof_invweight0.at[:].set(jnp.stack([t, t, t, r, r, r], -1).reshape(-1))
    return {"body_invweight0": body, "dof_invweight0": dof}


def initial_data(mx: mjx.Model, obj: Objects) -> mjx.Data:
    d = mjx.make_data(mx)
    qpos = jnp.concatenate([obj.pos, obj.quat], -1).reshape(-1)
    return d.replace(qpos=qpos)


def contact_table(mx: mjx.Model, d: mjx.Data, n_obj: int, tol: float):
    """Contact pairs as slot ids, positions, normals and forces (elliptic cone, condim 3: the
    constraint rows are the normal force and the two tangential forces, in the contact frame)."""
    c = d._impl.contact
    body = jnp.asarray(np.asarray(mx.geom_bodyid)) - 1  # -1 = table (world body)
    pair = body[c.geom]  # [C,2]
    addr = c.efc_address
    rows = d._impl.efc_force[jnp.maximum(addr, 0)[:, None] + jnp.arange(3)[None]]
    normal = rows[:, 0]
    force = rows * (addr >= 0)[:, None]
    active = (addr >= 0) & (c.dist < tol) & (normal > 1e-6)
    return pair, c.pos, c.frame.reshape(-1, 9)[:, :3], force, active


def support_from_contacts(obj: Objects, pair, nrm, force, active):
    """on[i, j]: i touches j through a contact whose normal is near vertical with i above j."""
    N = obj.shape.shape[0]
    a, b = pair[:, 0], pair[:, 1]
    za = jnp.where(a >= 0, obj.pos[jnp.maximum(a, 0), 2], -1.0)
    zb = jnp.where(b >= 0, obj.pos[jnp.maximum(b, 0), 2], -1.0)
    vertical = jnp.abs(nrm[:, 2]) > 0.7
    upper = jnp.where(za > zb, a, b)
    lower = jnp.where(za > zb, b, a)
    lower_col = jnp.where(lower < 0, N, lower)
    ok = active & vertical & (upper >= 0)
    on = jnp.zeros((N, N + 1), bool).at[jnp.maximum(upper, 0), lower_col].max(ok)
    fn = jnp.zeros((N, N + 1)).at[jnp.maximum(upper, 0), lower_col].add(jnp.where(ok, force[:, 0], 0.0))
    return on, fn


def make_settle(cfg: SceneConfig):
    """A pure function objects -> Labels: step the MJX scene to rest and read its contacts."""
    _, mx = scene_model(cfg)
    N = cfg.max_objects

    def settle(obj: Objects) -> Labels:
        m = apply_objects(mx, obj)
        d = initial_data(m, obj)
        with mjx_fixes.robust_plane_cylinder():  # MJX's own collider lifts upright cylinders in f32
            d = jax.lax.fori_loop(0, cfg.settle_steps, lambda _, dd: mjx.step(m, dd), d)
            d = mjx.forward(m, d)
        qpos = d.qpos.reshape(N, 7)
        settled = obj.replace(pos=qpos[:, :3], quat=qpos[:, 3:])
        pair, cpos, nrm, force, active = contact_table(m, d, N, cfg.contact_tol)
        on, fn = support_from_contacts(settled, pair, nrm, force, active)
        exists_ext = jnp.concatenate([obj.exists, jnp.array([True])])  # index -1 = table
        active = active & exists_ext[pair[:, 0]] & exists_ext[pair[:, 1]]
        on = on & obj.exists[:, None] & exists_ext[None, :]
        pair = jnp.where(active[:, None], pair, NO_SUPPORT)
        return Labels(settled, pair, cpos, nrm, force, active, on, fn)

    return settle


def intended_on(obj: Objects) -> jax.Array:
    """The generator's support tree as the same [N, N+1] relation (column N = table)."""
    N = obj.shape.shape[0]
    col = jnp.where(obj.support == TABLE_SUPPORT, N, obj.support)
    return (col[:, None] == jnp.arange(N + 1)[None]) & obj.exists[:, None]


def support_chain(on: jax.Array, i: int) -> list[int]:
    """Host helper: slot ids from object i down to the table (-1)."""
    on = np.asarray(on)
    N = on.shape[0]
    chain, cur = [i], i
    for _ in range(N + 1):
        below = np.flatnonzero(on[cur])
        if below.size == 0:
            break
        nxt = int(below[0])
        if nxt == N:
            chain.append(-1)
            break
        chain.append(nxt)
        cur = nxt
    return chain


def render_views(obj: Objects, cams) -> dict[str, jax.Array]:
    """RGB/depth/segmentation for a sequence of cameras; masks[k] = seg == OBJECT0 + k."""
    out = [render_lib.render(obj, c) for c in cams]
    rgb = jnp.stack([o[0] for o in out])
    depth = jnp.stack([o[1] for o in out])
    seg = jnp.stack([o[2] for o in out])
    N = obj.shape.shape[0]
    masks = seg[:, None] == (render_lib.OBJECT0 + jnp.arange(N))[None, :, None, None]
    return {"rgb": rgb, "depth": depth, "seg": seg, "masks": masks}


def make_labeller(cfg: SceneConfig, width: int = 64, height: int = 64, n_random_cameras: int = 0):
    """key -> (Objects, Labels, views, cameras): one fully labelled scene; vmap/jit over keys."""
    settle = make_settle(cfg)
    named = [render_lib.named_camera(n, width, height) for n in render_lib.NAMED_CAMERAS]

    def label(key):
        k_obj, k_cam = jax.random.split(key)
        obj = sample_objects(k_obj, cfg)
        labels = settle(obj)
        rand = [render_lib.random_camera(k, width, height) for k in jax.random.split(k_cam, max(n_random_cameras, 1))[:n_random_cameras]]
        cams = named + rand
        views = render_views(labels.objects, cams)
        K = jnp.stack([c.K for c in cams])
        T = jnp.stack([c.T for c in cams])
        return obj, labels, views, {"K": K, "T": T}

    return label

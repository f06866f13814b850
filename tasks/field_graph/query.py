"""One query API over a scene state, ground truth or predicted (seed 000: "each query a first-class
operation on the state S_t = (Phi, G)").

    q = SceneQuery.ground_truth(objects, labels, scene_cfg)       # tabletop Objects + MJX Labels
    q = SceneQuery.predicted(FieldBeliefs(...), scene_cfg, template)  # belief field + graph
    q.sdf(x)  q.normal(x)  q.material(x, d)                      # world-frame points (m)
    q.grasp_band(i)  q.support_chain(i)  q.contact_response(a, b)  q.what_if_remove(i)

Every answer is a JSON-ready dict. Objects are scene slots 0..N-1; -1 is the table.

Backends. `GroundTruthBeliefs` answers from the generator and MJX: exact analytic SDFs
(`tabletop/sdf.py`), catalogue materials (`tabletop/materials.py`), the support relation MJX's
contacts produced (`Labels.on`), sigma = 0. `FieldBeliefs` answers from a trained `BeliefField`
(one latent per slot, object poses and a support relation from the graph): SDF mean/sigma,
autodiff normals and curvature, gated material heads with their log-normal sigmas, mass as
(volume of sdf_mean < 0) x density. The field has no crush head: F_crush comes from the graph's
belief (`crush_mean`, `crush_sigma`), unknown (inf) by default.

Formulas (g = 9.81 m/s^2):

* grasp band: F_min = m g / (2 mu) (two frictional faces carry the weight), F_max = F_crush.
  With log-normal beliefs, log F_min has sigma sqrt(s_m^2 + s_mu^2); `f_min_95` is the 95 %
  interval. `safe_band_N` is [F_min upper 95 %, F_max lower 95 %] or None when they cross.
* contact response of `upper` resting on `lower` (the order comes from the support relation):
  N = g x (mass of `upper` and everything it carries), unless a normal force is given;
  mu = max(mu_upper, mu_lower) (MuJoCo's friction combination; the scene table's 0.01 never
  wins); max static friction F_t = mu N.
  Deformation: Hertz with equivalent radii R_i = 1 / H_i, H_i = (k1 + k2) / 2 = Laplacian(sdf)/2
  at the contact point (exact for a sphere), 1/R* = 1/R_upper + 1/R_lower,
  1/E* = (1 - nu_u^2)/E_u + (1 - nu_l^2)/E_l (the table is rigid):
      delta = (9 N^2 / (16 R* E*^2))^(1/3),  a = sqrt(R* delta),  p_max = 3 N / (2 pi a^2).
  When both surfaces are flat (R* > 1 m) Hertz does not apply; a rigid flat punch of the
  smaller footprint area A on an elastic half-space is used instead: a = sqrt(A / pi),
  delta = N / (2 a E*), p_mean = N / A. Contact points are found by casting a ray along the
  vertical through each object's centre (stacks are centred by the generator).
* what-if remove: the object is parked off the table, the MJX scene is stepped from the
  current (settled) poses with `scenes.make_settle`, and every remaining object whose centre
  dropped by more than `fall_threshold` (1 cm) is reported as falling.

Elastic constants are not in the tabletop catalogue; `ELASTIC` below holds representative
handbook values (Young's modulus, Poisson ratio), labelled as engineering assumptions. The
belief field's `stiffness` and `poisson` heads are *unsupervised* (see field.HEAD_SUPERVISION),
so a predicted contact response's deformation is a prior-level guess and says so.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any

import flax.serialization
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.tasks.field_graph import field as field_lib
from mjxlab.tasks.tabletop import materials as mat_lib
from mjxlab.tasks.tabletop import scenes
from mjxlab.tasks.tabletop import sdf as sdf_lib

G = scenes.G
TABLE = -1
TABLE_FRICTION = 0.01  # the table geom's friction in scenes.scene_xml

# (Young's modulus Pa, Poisson ratio): representative handbook values (e.g. Engineering ToolBox
# "Young's Modulus"; Ashby materials charts). Engineering assumptions, not measurements:
# wood along the grain, ABS-like plastic, flexible PU foam, soda-lime glass, egg shell as a whole.
ELASTIC: dict[str, tuple[float, float]] = {
    "steel": (200e9, 0.30), "wood": (11e9, 0.35), "rubber": (0.05e9, 0.49), "plastic": (2.3e9, 0.35),
    "foam": (1e6, 0.30), "glass": (70e9, 0.22), "egg": (30e9, 0.30),
}
ELASTIC_SOURCE = "representative handbook values (Engineering ToolBox, Ashby charts); engineering assumptions"
FLAT_RADIUS = 1.0  # m: an equivalent radius above this is a flat contact (flat-punch model)
GATE_WIDTH = field_lib.BeliefField().gate_width  # ground truth uses the field's gate: same "unknown" region


# ----------------------------------------------------------------------------- frames, truth

def to_local(pos, quat, x):
    return sdf_lib.quat_rotate(sdf_lib.quat_conj(quat), x - pos)


def true_curvature_local(shape, size, p, tol: float = 1e-3):
    """k1 + k2 (= Laplacian of the exact SDF) at a surface point: sphere 2/r, box faces 0,
    cylinder caps 0 and side 1/r. Written out because the SDF Hessian is NaN on the surface."""
    cyl = jnp.where(jnp.abs(p[2]) >= size[1] - tol, 0.0, 1.0 / size[0])
    return jnp.select([shape == sdf_lib.SPHERE, shape == sdf_lib.CYLINDER], [2.0 / size[0], cyl], 0.0)


# ----------------------------------------------------------------------------- beliefs

@flax.struct.dataclass
class GroundTruthBeliefs:
    """What the generator and MJX know: exact, sigma 0."""
    objects: scenes.Objects  # poses after settling when built from Labels
    on: jax.Array  # [N, N+1] bool, column N = table
    normal_force_on: jax.Array  # [N, N+1] MJX contact normal force (N); zeros when unknown
    young: jax.Array  # [N] Pa (ELASTIC by material)
    poisson: jax.Array  # [N]

    @classmethod
    def from_scene(cls, objects: scenes.Objects, labels: scenes.Labels | None = None) -> "GroundTruthBeliefs":
        """Settled poses and MJX's support relation from `labels`; without labels the generator's
        poses and intended support tree (its analytic stacks start at rest)."""
        names = [mat_lib.NAMES[int(m)] for m in np.asarray(objects.material)]
        young = jnp.array([ELASTIC[n][0] for n in names], jnp.float32)
        poisson = jnp.array([ELASTIC[n][1] for n in names], jnp.float32)
        if labels is None:
            N = objects.shape.shape[0]
            return cls(objects, scenes.intended_on(objects), jnp.zeros((N, N + 1)), young, poisson)
        return cls(labels.objects, labels.on, labels.normal_force_on, young, poisson)

    @property
    def exists(self):
        return self.objects.exists

    @property
    def pos(self):
        return self.objects.pos

    @property
    def quat(self):
        return self.objects.quat


@flax.struct.dataclass
class FieldBeliefs:
    """A belief field plus the graph's per-slot state: latents, poses, support, crush belief."""
    variables: Any  # BeliefField variables ({"params": ...})
    latents: jax.Array  # [N, latent_dim]
    pos: jax.Array  # [N, 3]
    quat: jax.Array  # [N, 4]
    exists: jax.Array  # [N] bool
    on: jax.Array  # [N, N+1] support probabilities or bools (column N = table)
    crush_mean: jax.Array  # [N] N (inf = unknown / does not crush)
    crush_sigma: jax.Array  # [N]
    field: field_lib.BeliefField = flax.struct.field(pytree_node=False)
    extent: float = flax.struct.field(pytree_node=False, default=0.08)  # object-frame box (m)
    grid: int = flax.struct.field(pytree_node=False, default=32)  # volume / surface grid per axis

    @classmethod
    def load(cls, results_dir: str | Path, slots: list[int], pos, quat, on, crush_mean=None,
             crush_sigma=None, extent: float = 0.08) -> "FieldBeliefs":
        """Beliefs from an Experiment D results directory: `slots[k]` = which trained latent
        (0 wood block, 1 rubber ball, 2 metal cylinder) scene slot k uses."""
        from mjxlab.tasks.field_graph.experiments import neural_field as nf

        d = Path(results_dir)
        for f in ("field_config.json", "field_params.msgpack"):
            if not (d / f).is_file():
                raise FileNotFoundError(f"{d / f} is missing: run `mjxlab experiment neural_field CONFIG` and pass "
                                        "its results directory")
        field = field_lib.FieldConfig(**json.loads((d / "field_config.json").read_text())).build()
        template = nf.init_trainable(field, jax.random.PRNGKey(0))
        trained = flax.serialization.from_bytes(template, (d / "field_params.msgpack").read_bytes())
        N = len(slots)
        inf = jnp.full((N,), jnp.inf)
        return cls(trained["field"], trained["latents"][jnp.asarray(slots)], jnp.asarray(pos), jnp.asarray(quat),
                   jnp.ones((N,), bool), jnp.asarray(on), inf if crush_mean is None else jnp.asarray(crush_mean),
                   jnp.zeros((N,)) if crush_sigma is None else jnp.asarray(crush_sigma), field, extent)


Beliefs = GroundTruthBeliefs | FieldBeliefs
_UP = jnp.array([0.0, 0.0, 1.0])


def _is_truth(b: Beliefs) -> bool:
    return isinstance(b, GroundTruthBeliefs)


def local_sdf(b: Beliefs, i, p):
    """(mean, sigma) of object i's SDF at local point p [3]."""
    if _is_truth(b):
        o = b.objects
        return sdf_lib.sdf_local(o.shape[i], o.size[i], p), jnp.zeros(())
    out = b.field.apply(b.variables, p, _UP, None, b.latents[i])
    return out["sdf_mean"], out["sdf_sigma"]


def local_normal(b: Beliefs, i, p):
    if _is_truth(b):
        return sdf_lib.normal_local(b.objects.shape[i], b.objects.size[i], p)
    return field_lib.sdf_normal(b.field.apply, b.variables, p, b.latents[i])


def local_curvature(b: Beliefs, i, p):
    """k1 + k2 at a surface point p (local frame)."""
    if _is_truth(b):
        return true_curvature_local(b.objects.shape[i], b.objects.size[i], p)
    return field_lib.sdf_curvature(b.field.apply, b.variables, p, b.latents[i])


def local_material(b: Beliefs, i, p, d):
    """Material beliefs of object i at local p with direction d (None: averaged over axes).

    Ground truth returns the catalogue inside and within the field's gate width of the surface,
    and the field's prior beyond it, so both backends answer "unknown" the same way in empty space.
    """
    names = ("density", "friction", "stiffness")
    if _is_truth(b):
        o, prior = b.objects, field_lib.FieldPrior()
        near = sdf_lib.sdf_local(o.shape[i], o.size[i], p) <= GATE_WIDTH
        truth = {"density": mat_lib.table()["density"][o.material[i]], "friction": o.friction[i], "stiffness": b.young[i]}
        out = {}
        for n in names:
            med, s = getattr(prior, n)
            out[n] = (jnp.where(near, truth[n], med), jnp.where(near, 0.0, s))
        out["restitution"] = (jnp.where(near, o.restitution[i], 0.5), jnp.where(near, 0.0, math.sqrt(1 / 20)))
        out["poisson"] = (jnp.where(near, b.poisson[i], 0.25), jnp.where(near, 0.0, 0.5 * math.sqrt(1 / 20)))
        return out
    f = b.field.apply(b.variables, p, d, None, b.latents[i])
    out = {n: (f[n], f[f"{n}_log_sigma"]) for n in names}  # (median, sigma of log)
    for n in ("restitution", "poisson"):
        a, be = f[f"{n}_alpha"], f[f"{n}_beta"]
        out[n] = (f[n], field_lib.BETA_UPPER[n] * jnp.sqrt(a * be / ((a + be) ** 2 * (a + be + 1))))
    return out


def _nearest(b: Beliefs, x):
    """Per-object world SDF [N] (inf for empty slots) and the nearest object."""
    def one(i):
        return local_sdf(b, i, to_local(b.pos[i], b.quat[i], x))
    N = b.pos.shape[0]
    d, s = jax.vmap(one)(jnp.arange(N))
    d = jnp.where(b.exists, d, jnp.inf)
    return d, s, jnp.argmin(d)


@jax.jit
def _sdf_query(b: Beliefs, x):
    d, s, i = _nearest(b, x)
    return d, s, i


@jax.jit
def _normal_query(b: Beliefs, x):
    d, _, i = _nearest(b, x)
    n_local = local_normal(b, i, to_local(b.pos[i], b.quat[i], x))
    return sdf_lib.quat_rotate(b.quat[i], n_local), i, d[i]


@functools.partial(jax.jit, static_argnames="directional")
def _material_query(b: Beliefs, x, d, directional: bool):
    dist, _, i = _nearest(b, x)
    p = to_local(b.pos[i], b.quat[i], x)
    d_local = sdf_lib.quat_rotate(sdf_lib.quat_conj(b.quat[i]), d) if directional else None
    return local_material(b, i, p, d_local), i, dist[i]


@jax.jit
def _object_summary(b: Beliefs, i):
    """Mass, friction, elastic constants of object i as (mean, sigma-of-log) pairs."""
    if _is_truth(b):
        o = b.objects
        zero = jnp.zeros(())
        return {"mass": (o.mass[i], zero), "friction": (o.friction[i], zero), "crush": (o.crush_force[i], zero),
                "young": (b.young[i], zero), "poisson": (b.poisson[i], zero)}
    a = (jnp.arange(b.grid) + 0.5) / b.grid * 2 * b.extent - b.extent
    pts = jnp.stack(jnp.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)
    f = b.field.apply(b.variables, pts, None, None, b.latents[i])
    inside = f["sdf_mean"] < 0
    shell = jnp.abs(f["sdf_mean"]) < 2 * b.extent / b.grid  # surface cells
    mean_in = lambda v, w: jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1)  # noqa: E731
    volume = jnp.sum(inside) * (2 * b.extent / b.grid) ** 3
    return {"mass": (volume * jnp.exp(mean_in(f["density_log_mean"], inside)), mean_in(f["density_log_sigma"], inside)),
            "friction": (jnp.exp(mean_in(f["friction_log_mean"], shell)), mean_in(f["friction_log_sigma"], shell)),
            "crush": (b.crush_mean[i], b.crush_sigma[i] / jnp.maximum(b.crush_mean[i], 1e-9)),
            "young": (jnp.exp(mean_in(f["stiffness_log_mean"], shell)), mean_in(f["stiffness_log_sigma"], shell)),
            "poisson": (mean_in(f["poisson"], inside), jnp.zeros(()))}


@functools.partial(jax.jit, static_argnames="n_iter")
def _ray_surface(b: Beliefs, i, direction_world, n_iter: int = 48):
    """Local surface point of object i hit by the ray from far along `direction_world` towards
    its centre (sphere tracing; exact SDFs converge in a few steps), its curvature and normal."""
    u = sdf_lib.quat_rotate(sdf_lib.quat_conj(b.quat[i]), direction_world)
    start = 0.5 * u  # 50 cm out: beyond any tabletop object

    def step(_, p):  # an SDF never overshoots along a ray: |sdf| <= distance to the surface
        return p - jnp.maximum(local_sdf(b, i, p)[0], 0.0) * u
    p = jax.lax.fori_loop(0, n_iter, step, start)
    return p, local_curvature(b, i, p), u


@functools.partial(jax.jit, static_argnames="res")
def _footprint_area(b: Beliefs, i, p_surface, u, res: int = 160, depth: float = 1e-3):
    """Area of object i's cross-section `depth` inside its surface at p_surface, normal u."""
    tangent1 = jnp.cross(u, jnp.where(jnp.abs(u[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0])))
    tangent1 = tangent1 / jnp.linalg.norm(tangent1)
    tangent2 = jnp.cross(u, tangent1)
    half = 0.08  # m: 1 mm cells at res 160; tabletop objects are at most 10 cm across
    a = (jnp.arange(res) + 0.5) / res * 2 * half - half
    A, B = jnp.meshgrid(a, a)
    pts = p_surface - depth * u + A.reshape(-1, 1) * tangent1 + B.reshape(-1, 1) * tangent2
    d = jax.vmap(lambda p: local_sdf(b, i, p)[0])(pts)
    return jnp.sum(d < 0) * (2 * half / res) ** 2


# ----------------------------------------------------------------------------- the API

def _f(x) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None  # JSON has no inf: None means unbounded / unknown


def _vec(x) -> list[float]:
    return [float(v) for v in np.asarray(x)]


@dataclasses.dataclass
class SceneQuery:
    """Queries over one scene. `scene_objects` + `scene_cfg` are what `what_if_remove` simulates
    (ground truth: the settled scene; predicted: a template whose mass/friction are the beliefs)."""
    beliefs: Beliefs
    scene_cfg: scenes.SceneConfig | None = None
    scene_objects: scenes.Objects | None = None
    # per-object mass/friction/elastic summaries, computed once (a field integrates a grid per
    # object for them); a query keeps its beliefs: for other beliefs build another SceneQuery
    _summaries: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def ground_truth(cls, objects: scenes.Objects, labels: scenes.Labels | None = None,
                     scene_cfg: scenes.SceneConfig | None = None) -> "SceneQuery":
        b = GroundTruthBeliefs.from_scene(objects, labels)
        return cls(b, scene_cfg, b.objects)

    @classmethod
    def predicted(cls, beliefs: FieldBeliefs, scene_cfg: scenes.SceneConfig | None = None,
                  template: scenes.Objects | None = None) -> "SceneQuery":
        """`template` gives MJX primitives for dreaming; its poses, masses and frictions are
        replaced by the beliefs (so what-if simulates what the robot believes, not the truth), its
        objects that the beliefs do not hold to exist are parked off the table, and the rest are
        placed as the believed support relation says (`rest_on_support`)."""
        q = cls(beliefs, scene_cfg)
        if template is not None:
            believed = np.asarray(beliefs.exists) & np.asarray(template.exists)
            summary = [q._summary(k) for k in range(beliefs.pos.shape[0])]
            keep = lambda belief, old: jnp.where(believed.reshape(-1, *[1] * (old.ndim - 1)), belief, old)  # noqa: E731
            believed_scene = park(template.replace(
                mass=keep(jnp.array([float(s["mass"][0]) for s in summary], jnp.float32), template.mass),
                friction=keep(jnp.array([float(s["friction"][0]) for s in summary], jnp.float32), template.friction),
                pos=keep(beliefs.pos, template.pos), quat=keep(beliefs.quat, template.quat)), ~believed)
            q.scene_objects = rest_on_support(believed_scene, np.asarray(beliefs.on) & believed[:, None])
        return q

    def _summary(self, i: int) -> dict:
        if i not in self._summaries:
            self._summaries[i] = jax.device_get(_object_summary(self.beliefs, i))
        return self._summaries[i]

    @property
    def backend(self) -> str:
        return "ground_truth" if _is_truth(self.beliefs) else "belief_field"

    def _check(self, i: int, allow_table: bool = False) -> int:
        N = int(self.beliefs.pos.shape[0])
        if allow_table and i == TABLE:
            return i
        if not 0 <= i < N or not bool(self.beliefs.exists[i]):
            present = [k for k in range(N) if bool(self.beliefs.exists[k])]
            raise ValueError(f"object {i} is not in the scene; objects present: {present}"
                             + (" (or -1 for the table)" if allow_table else ""))
        return i

    # --- geometry ---------------------------------------------------------------------------
    def sdf(self, point) -> dict:
        """Signed distance (m) from a world point to the scene's objects (the table excluded)."""
        d, s, i = jax.device_get(_sdf_query(self.beliefs, jnp.asarray(point, jnp.float32)))
        return {"query": "sdf", "backend": self.backend, "point": _vec(point), "sdf_m": _f(d[i]),
                "sdf_sigma_m": _f(s[i]), "nearest_object": int(i),
                "per_object_m": [_f(v) if np.isfinite(v) else None for v in d]}

    def normal(self, point) -> dict:
        """Outward unit normal of the nearest object at a world point: grad sdf / |grad sdf|."""
        n, i, d = jax.device_get(_normal_query(self.beliefs, jnp.asarray(point, jnp.float32)))
        return {"query": "normal", "backend": self.backend, "point": _vec(point), "normal": _vec(n),
                "object": int(i), "sdf_m": _f(d)}

    def material(self, point, direction=None) -> dict:
        """Material beliefs of the nearest object at a world point (prior far from surfaces).
        Log-normal quantities report (median, sigma of log); Beta ones (mean, sigma)."""
        x = jnp.asarray(point, jnp.float32)
        d = jnp.asarray(direction if direction is not None else (0.0, 0.0, 1.0), jnp.float32)
        out, i, dist = jax.device_get(_material_query(self.beliefs, x, d / jnp.linalg.norm(d), direction is not None))
        heads = {k: {"value": _f(m), "sigma": _f(s), "supervision": _supervision(self.backend, k)}
                 for k, (m, s) in out.items()}
        return {"query": "material", "backend": self.backend, "point": _vec(point), "object": int(i),
                "sdf_m": _f(dist), "direction": None if direction is None else _vec(direction), **heads}

    # --- control ----------------------------------------------------------------------------
    def grasp_band(self, i: int, g: float = G) -> dict:
        """Safe grip force range of object i: F_min = m g / (2 mu), F_max = F_crush."""
        i = self._check(i)
        s = self._summary(i)
        (m, s_m), (mu, s_mu), (crush, s_c) = s["mass"], s["friction"], s["crush"]
        f_min = float(m) * g / (2 * float(mu))
        s_f = math.hypot(float(s_m), float(s_mu))
        lo, hi = f_min * math.exp(-1.96 * s_f), f_min * math.exp(1.96 * s_f)
        crush = float(crush)
        c_lo = crush * math.exp(-1.96 * float(s_c)) if math.isfinite(crush) else crush
        band = [hi, _f(c_lo)] if hi < c_lo else None
        return {"query": "grasp_band", "backend": self.backend, "object": i, "mass_kg": float(m), "mass_log_sigma": float(s_m),
                "friction": float(mu), "friction_log_sigma": float(s_mu), "f_min_N": f_min, "f_min_log_sigma": s_f,
                "f_min_95_N": [lo, hi], "f_max_N": _f(crush), "f_max_log_sigma": float(s_c), "safe_band_N": band,
                "formula": "F_min = m g / (2 mu); F_max = F_crush (None = does not crush / unknown)"}

    # --- relations ----------------------------------------------------------------------------
    def _on(self) -> np.ndarray:
        return np.asarray(self.beliefs.on, np.float32) > 0.5

    def support_chain(self, i: int) -> dict:
        """Slots from object i down to the table (-1), following the support relation."""
        i = self._check(i)
        return {"query": "support_chain", "backend": self.backend, "object": i,
                "chain": scenes.support_chain(self._on(), i), "carried": self._carried(i)}

    def _carried(self, i: int) -> list[int]:
        """Every object resting on i directly or through others (what lifting i would lift)."""
        on, out, frontier = self._on(), [], [i]
        while frontier:
            k = frontier.pop()
            for j in np.flatnonzero(on[:, k]):
                if int(j) not in out and int(j) != i:
                    out.append(int(j))
                    frontier.append(int(j))
        return sorted(out)

    def contact_response(self, a: int, b: int, normal_force: float | None = None, g: float = G) -> dict:
        """Friction capacity and elastic deformation of the contact between a and b (-1 = table)."""
        a, b = self._check(a), self._check(b, allow_table=True)
        on, N_slots = self._on(), int(self.beliefs.pos.shape[0])
        col = lambda k: N_slots if k == TABLE else k  # noqa: E731
        if on[a, col(b)]:
            upper, lower = a, b
        elif b != TABLE and on[b, col(a)]:
            upper, lower = b, a
        else:
            upper, lower = a, b
        touching = bool(on[upper, col(lower)])
        summ = {k: self._summary(k) for k in {upper, lower} - {TABLE}}
        carried = [upper, *self._carried(upper)]
        weight = g * sum(float(self._summary(k)["mass"][0]) for k in carried)
        N = float(normal_force) if normal_force is not None else (weight if touching else 0.0)
        mu_u = float(summ[upper]["friction"][0])
        mu_l = TABLE_FRICTION if lower == TABLE else float(summ[lower]["friction"][0])
        mu = max(mu_u, mu_l)
        down = jnp.array([0.0, 0.0, -1.0])
        p_u, curv_u, u_u = jax.device_get(_ray_surface(self.beliefs, upper, down))
        inv_E = (1 - float(summ[upper]["poisson"][0]) ** 2) / float(summ[upper]["young"][0])
        H_u = max(float(curv_u) / 2, 0.0)
        if lower == TABLE:
            H_l, area_l = 0.0, math.inf
        else:
            p_l, curv_l, u_l = jax.device_get(_ray_surface(self.beliefs, lower, -down))
            H_l = max(float(curv_l) / 2, 0.0)
            inv_E += (1 - float(summ[lower]["poisson"][0]) ** 2) / float(summ[lower]["young"][0])
            area_l = float(_footprint_area(self.beliefs, lower, jnp.asarray(p_l), jnp.asarray(u_l)))
        E_star = 1.0 / inv_E
        inv_R = H_u + H_l
        out = {"query": "contact_response", "backend": self.backend, "upper": upper, "lower": lower,
               "in_contact": touching, "normal_force_N": N, "normal_force_source": "given" if normal_force is not None
               else "weight of upper and what it carries", "carried": carried, "friction_upper": mu_u,
               "friction_lower": mu_l, "mu_contact": mu, "max_static_friction_N": mu * N,
               "effective_modulus_Pa": E_star,
               "elastic_source": ELASTIC_SOURCE if self.backend == "ground_truth" else "belief field (unsupervised heads)"}
        if _is_truth(self.beliefs) and touching:
            out["mjx_normal_force_N"] = float(self.beliefs.normal_force_on[upper, col(lower)])
        if inv_R > 1.0 / FLAT_RADIUS:
            R = 1.0 / inv_R
            delta = (9 * N**2 / (16 * R * E_star**2)) ** (1 / 3)
            a_c = math.sqrt(R * delta)
            out.update(model="hertz", effective_radius_m=R, deformation_m=delta, contact_radius_m=a_c,
                       max_pressure_Pa=3 * N / (2 * math.pi * a_c**2) if a_c > 0 else 0.0)
        else:
            area_u = float(_footprint_area(self.beliefs, upper, jnp.asarray(p_u), jnp.asarray(u_u)))
            A = min(area_u, area_l)
            a_c = math.sqrt(A / math.pi)
            out.update(model="flat_punch", contact_area_m2=A, contact_radius_m=a_c,
                       deformation_m=N / (2 * a_c * E_star) if a_c > 0 else None, mean_pressure_Pa=N / A if A > 0 else None)
        return out

    # --- dreaming ----------------------------------------------------------------------------
    def what_if_remove(self, i: int, fall_threshold: float = 0.01, settle_steps: int | None = None) -> dict:
        """Remove object i, step the MJX scene from the current poses, report what falls."""
        i = self._check(i)
        if self.scene_cfg is None or self.scene_objects is None:
            raise ValueError("what_if_remove needs the scene's MJX primitives: build the query with scene_cfg= (and, "
                             "for a predicted scene, template=)")
        cfg = self.scene_cfg if settle_steps is None else dataclasses.replace(self.scene_cfg, settle_steps=settle_steps)
        obj = jax.tree.map(jnp.asarray, self.scene_objects)
        after = jax.device_get(_settle(cfg)(park(obj, np.arange(obj.pos.shape[0]) == i)))
        before_z, after_z = np.asarray(obj.pos[:, 2]), np.asarray(after.objects.pos[:, 2])
        drop = before_z - after_z
        others = [k for k in range(obj.pos.shape[0]) if bool(obj.exists[k]) and k != i]
        falls = [k for k in others if drop[k] > fall_threshold]
        return {"query": "what_if_remove", "backend": self.backend, "removed": i, "falls": falls,
                "height_drop_m": {str(k): float(drop[k]) for k in others}, "fall_threshold_m": fall_threshold,
                "simulated_s": cfg.settle_steps * cfg.timestep,
                "support_after": {str(k): scenes.support_chain(np.asarray(after.on), k) for k in others}}

    def answer(self, question: str, *args) -> dict:
        """Dispatch by name (the CLI's entry point)."""
        table = {"sdf": self.sdf, "normal": self.normal, "material": self.material, "grasp_band": self.grasp_band,
                 "support_chain": self.support_chain, "contact_response": self.contact_response,
                 "what_if_remove": self.what_if_remove}
        if question not in table:
            raise ValueError(f"unknown query {question!r}; available: {', '.join(QUESTIONS)}")
        return table[question](*args)


QUESTIONS = ("sdf", "normal", "material", "grasp_band", "support_chain", "contact_response", "what_if_remove")


def park(obj: scenes.Objects, mask) -> scenes.Objects:
    """Take the slots in `mask` [N] out of the scene: parked off the table, where the generator
    parks empty slots (they still simulate there, alone)."""
    mask = jnp.asarray(mask)
    k = jnp.arange(obj.pos.shape[0])
    parked = jnp.stack([2.0 + 0.3 * k, jnp.full(k.shape, 2.0), scenes.half_height(obj.shape, obj.size)], -1)
    return obj.replace(exists=obj.exists & ~mask, pos=jnp.where(mask[:, None], parked, obj.pos),
                       quat=jnp.where(mask[:, None], jnp.array([1.0, 0, 0, 0]), obj.quat),
                       support=jnp.where(mask, scenes.NO_SUPPORT, obj.support))


def rest_on_support(obj: scenes.Objects, on) -> scenes.Objects:
    """The believed scene made to agree with the believed support relation `on` [N, N+1] before it
    is simulated: an object believed on the table stands on it; one believed on b rests on b's top
    face, centred. Poses read from pixels are centimetres off (most for stacked objects: more than
    a top face is wide), so a stack the graph believes in would otherwise often start inside its
    support or hanging over an edge and fall apart while settling, before anything is removed;
    centred is the most stable placement the support belief allows. Bottom objects first."""
    on = np.asarray(on, bool)
    exists = np.asarray(obj.exists, bool)
    pos = np.array(obj.pos, np.float32)
    half = np.asarray(scenes.half_height(obj.shape, obj.size))
    chains = {k: scenes.support_chain(on, k) for k in np.flatnonzero(exists)}
    for k in sorted(chains, key=lambda k: len(chains[k])):
        below = chains[k][1] if len(chains[k]) > 1 else TABLE
        if below == TABLE or not exists[below]:
            pos[k, 2] = half[k]
        else:
            pos[k] = [pos[below, 0], pos[below, 1], pos[below, 2] + half[below] + half[k]]
    return obj.replace(pos=jnp.asarray(pos))


def _supervision(backend: str, head: str) -> str:
    if backend == "ground_truth":
        return "ground truth (catalogue)" if head != "stiffness" and head != "poisson" else "assumed (ELASTIC table)"
    return field_lib.HEAD_SUPERVISION.get(head, "unsupervised")


@functools.lru_cache(maxsize=4)
def _settle(cfg: scenes.SceneConfig):
    return jax.jit(scenes.make_settle(cfg))


def scene_from_seed(seed: int, cfg: scenes.SceneConfig) -> tuple[scenes.Objects, scenes.Labels | None]:
    """A sampled tabletop scene; settled in MJX unless cfg.settle_steps == 0."""
    obj = jax.device_get(jax.jit(lambda k: scenes.sample_objects(k, cfg))(jax.random.PRNGKey(seed)))
    labels = jax.device_get(_settle(cfg)(obj)) if cfg.settle_steps > 0 else None
    return obj, labels


def describe_scene(objects: scenes.Objects) -> list[dict]:
    return [{"object": k, "shape": sdf_lib.SHAPE_NAMES[int(objects.shape[k])],
             "material": mat_lib.NAMES[int(objects.material[k])], "size_m": _vec(objects.size[k]),
             "pos_m": _vec(objects.pos[k]), "mass_kg": float(objects.mass[k]), "support": int(objects.support[k])}
            for k in range(objects.shape.shape[0]) if bool(objects.exists[k])]


CLI_ARITY = {"scene": (0, 0), "sdf": (3, 3), "normal": (3, 3), "material": (3, 6), "grasp_band": (1, 1),
             "support_chain": (1, 1), "contact_response": (2, 3), "what_if_remove": (1, 1)}


def answer_cli(question: str, numbers: list[float], scene_seed: int, cfg: scenes.SceneConfig) -> dict:
    """`mjxlab query`: sample scene `scene_seed`, settle it, answer one question from numbers."""
    if question not in CLI_ARITY:
        raise ValueError(f"unknown query {question!r}; available: {', '.join(CLI_ARITY)}")
    lo, hi = CLI_ARITY[question]
    if not lo <= len(numbers) <= hi:
        raise ValueError(f"query {question!r} takes {lo if lo == hi else f'{lo}-{hi}'} numbers, got {len(numbers)}; "
                         "see `mjxlab query --help`")
    if question == "what_if_remove" and cfg.settle_steps == 0:
        raise ValueError("what_if_remove steps MJX: give --settle-steps > 0")
    objects, labels = scene_from_seed(scene_seed, cfg)
    q = SceneQuery.ground_truth(objects, labels, cfg)
    if question == "scene":
        return {"query": "scene", "scene_seed": scene_seed, "objects": describe_scene(q.scene_objects)}
    if question in ("sdf", "normal"):
        return q.answer(question, numbers)
    if question == "material":
        return q.material(numbers[:3], numbers[3:] or None)
    if question == "contact_response":
        return q.contact_response(int(numbers[0]), int(numbers[1]), numbers[2] if len(numbers) > 2 else None)
    return q.answer(question, int(numbers[0]))

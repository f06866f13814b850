"""The belief field Phi(x, d, t | z): one object's geometry, material, dynamics, appearance and
semantics as distributions at any query point (seed 000, Appendix A).

Frames and units. `x` is a position in the object's *local* frame, in metres (the frame of
`tabletop.sdf.sdf_local`: origin at the object's centre, MuJoCo size convention). World-frame
queries go through `query.py`, which applies the inverse object pose first. `d` is a unit
direction in the same local frame (it is re-normalised here), `t` is time in seconds, `z` the
object latent (the graph node state). All inputs broadcast against each other over the leading
axes: x [..., 3], d [..., 3] or None, t [...] or None, z [..., latent_dim].

Design (Appendix A, "shared trunk, branched heads"):

* trunk(Fourier(x), Fourier(t), z) -> h, with the input re-injected at the middle layer (skip);
* geometry, isotropic material, dynamics and semantics read `h` only;
* directional material (friction, stiffness, conductivity) and appearance read `h` and a
  Fourier encoding of `d`: the SDF cannot depend on the query direction by construction;
* normals and curvature are derivatives of `sdf_mean` (`sdf_normal`, `sdf_curvature`), never
  a head. The default activation is SiLU because ReLU makes every Hessian zero.

Outputs are a flat dict. Every head NAME has a point estimate `NAME` in physical units plus the
parameters of its distribution:

    Gaussian   NAME_mean, NAME_sigma                      (sdf, temperature, velocity, stress, strain)
    LogNormal  NAME_log_mean, NAME_log_sigma; NAME = exp(log_mean) (the median)
                                                          (density, friction, stiffness, conductivity)
    Beta       NAME_alpha, NAME_beta on [0, upper]; NAME = upper * alpha / (alpha + beta)
                                                          (restitution on [0,1], poisson on [0,0.5])
    logits     class_logits [..., C], affordance_logits [..., A];  color [..., 3], opacity [...]

Prior gate. Material and dynamics heads blend, in distribution-parameter space, between the
network and the `FieldPrior` with weight

    gate = sigmoid((gate_width - sdf_mean) / (gate_softness * gate_width))

computed on a stop-gradient copy of `sdf_mean` (so material losses never bend the geometry).
gate ~ 1 inside the object and within `gate_width` (1 cm by default) of its surface, ~0.02 at
2 * gate_width outside and < 1e-6 beyond 5 * gate_width: empty space far from the surface
answers with the prior and its (wide) uncertainty instead of an extrapolation. Appearance and
semantics are not gated. `material_gate` is returned too.

What MJX scenes can supervise is in `HEAD_SUPERVISION`: only sdf, density (mass), friction,
restitution, class, colour and rigid velocity have ground truth in tabletop scenes; temperature,
stiffness, conductivity, poisson, stress, strain, opacity and affordances do not, and their
outputs are prior-initialised, untrained heads ("unsupervised"), not estimates.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

FieldApply = Callable[..., dict[str, jax.Array]]  # apply_fn(variables, x, d, t, z) -> outputs

# ----------------------------------------------------------------------------------------------
# Which heads the tabletop MJX scenes can supervise (honest metadata, see module docstring).
# "supervised": Experiment D trains it against ground truth.
# "available":  tabletop scenes carry ground truth for it, Experiment D does not train it yet.
# "unsupervised": no ground truth exists in MJX scenes; the head is untrained (prior + noise).
# ----------------------------------------------------------------------------------------------
HEAD_SUPERVISION: dict[str, str] = {
    "sdf": "supervised",  # analytic SDF of the MJX primitive, tabletop/sdf.py
    "density": "supervised",  # materials.CATALOGUE density (mass = density * volume)
    "friction": "supervised",  # catalogue Coulomb mu; MuJoCo friction is isotropic, so only its
    #                            direction-average is grounded, the d-dependence is not
    "restitution": "available",  # catalogue value (MuJoCo soft contacts only approximate it)
    "class": "available",  # shape / material id of the scene slot
    "color": "available",  # scene colour (view-independent in the renderer)
    "velocity": "available",  # MJX body velocity (rigid: v + w x r)
    "temperature": "unsupervised",
    "poisson": "unsupervised",
    "stiffness": "unsupervised",  # MuJoCo contacts use solref/solimp, not a Young's modulus
    "conductivity": "unsupervised",
    "stress": "unsupervised",
    "strain": "unsupervised",
    "opacity": "unsupervised",
    "affordance": "unsupervised",
}
SUPERVISABLE_HEADS = tuple(k for k, v in HEAD_SUPERVISION.items() if v != "unsupervised")
UNSUPERVISED_HEADS = tuple(k for k, v in HEAD_SUPERVISION.items() if v == "unsupervised")

DIRECTIONAL_HEADS = ("friction", "stiffness", "conductivity", "color", "opacity")
GATED_HEADS = ("density", "temperature", "restitution", "poisson", "friction", "stiffness",
               "conductivity", "velocity", "stress", "strain")

HEAD_UNITS: dict[str, str] = {
    "sdf": "m", "density": "kg/m^3", "temperature": "K", "restitution": "1", "poisson": "1",
    "friction": "1", "stiffness": "Pa", "conductivity": "W/(m K)", "velocity": "m/s",
    "stress": "Pa (Voigt xx,yy,zz,yz,xz,xy)", "strain": "1 (Voigt xx,yy,zz,yz,xz,xy)",
    "color": "RGB in [0,1]", "opacity": "[0,1]", "class": "logits", "affordance": "logits",
}


def output_metadata() -> dict[str, dict[str, str]]:
    """Per head: units, supervision status, whether it reads `d`, whether it is prior-gated."""
    return {name: {"units": HEAD_UNITS[name], "supervision": status,
                   "directional": str(name in DIRECTIONAL_HEADS), "gated": str(name in GATED_HEADS)}
            for name, status in HEAD_SUPERVISION.items()}


@dataclasses.dataclass(frozen=True)
class FieldPrior:
    """What the field answers where it knows nothing (far from any surface): wide, physical.

    Log-normal priors are (median, sigma of log); Beta priors (alpha, beta); Gaussians
    (mean, sigma). Medians are mid-catalogue household values (materials.py spans foam 30 to
    steel 7850 kg/m^3 and mu 0.25-0.8), so one log-sigma covers the catalogue.
    """
    density: tuple[float, float] = (1000.0, 1.5)
    friction: tuple[float, float] = (0.45, 0.5)
    stiffness: tuple[float, float] = (1e9, 2.5)
    conductivity: tuple[float, float] = (1.0, 2.5)
    temperature: tuple[float, float] = (293.15, 10.0)
    restitution: tuple[float, float] = (2.0, 2.0)
    poisson: tuple[float, float] = (2.0, 2.0)
    velocity_sigma: float = 0.1  # m/s, mean 0
    stress_sigma: float = 1e3  # Pa, mean 0
    strain_sigma: float = 1e-3  # mean 0


LOGNORMAL_HEADS = ("density", "friction", "stiffness", "conductivity")
BETA_UPPER = {"restitution": 1.0, "poisson": 0.5}
VECTOR_HEADS = {"velocity": 3, "stress": 6, "strain": 6}


def fourier_features(v: jax.Array, num_frequencies: int) -> jax.Array:
    """[..., k] -> [..., k (1 + 2L)]: v, sin(2^l pi v), cos(2^l pi v) for l < L."""
    if num_frequencies == 0:
        return v
    freqs = (2.0 ** jnp.arange(num_frequencies)) * jnp.pi
    proj = (v[..., :, None] * freqs).reshape(*v.shape[:-1], -1)
    return jnp.concatenate([v, jnp.sin(proj), jnp.cos(proj)], axis=-1)


def _positive(raw: jax.Array, floor: float = 1e-4) -> jax.Array:
    return nn.softplus(raw) + floor


def _blend(gate: jax.Array, learned: jax.Array, prior: float | jax.Array) -> jax.Array:
    g = gate[..., None] if learned.ndim > gate.ndim else gate
    return g * learned + (1.0 - g) * prior


_ACTIVATIONS = {"silu": nn.silu, "relu": nn.relu, "softplus": nn.softplus, "tanh": jnp.tanh}


class BeliefField(nn.Module):
    """Phi(x, d, t | z) -> dict of distribution parameters (see module docstring).

    `position_scale` (m) normalises x before encoding and scales the SDF head: the network works
    in units of ~ one object (10 cm), so sizes of a few cm are neither tiny nor huge to it.
    """
    latent_dim: int = 128
    width: int = 256
    depth: int = 6
    pos_frequencies: int = 6
    dir_frequencies: int = 4
    time_frequencies: int = 2
    skip_layer: int | None = None  # layer that re-reads the input; None = depth // 2
    num_classes: int = 32
    num_affordances: int = 8
    position_scale: float = 0.1
    gate_width: float = 0.01  # m
    gate_softness: float = 0.25  # fraction of gate_width
    activation: Literal["silu", "relu", "softplus", "tanh"] = "silu"
    prior: FieldPrior = FieldPrior()

    def _act(self, h: jax.Array) -> jax.Array:
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"BeliefField.activation={self.activation!r}; use one of {sorted(_ACTIVATIONS)}")
        return _ACTIVATIONS[self.activation](h)

    @nn.compact
    def __call__(self, x: jax.Array, d: jax.Array | None, t: jax.Array | None,
                 z: jax.Array) -> dict[str, jax.Array]:
        x, d, t, z = self._broadcast(x, d, t, z)
        h = self._trunk(x, t, z)
        out: dict[str, jax.Array] = {}
        p = self.prior

        # every position-only head reads h through one Dense (one matmul, not ten; compiles faster)
        sizes = {"sdf": 2, "density": 2, "temperature": 2, "restitution": 2, "poisson": 2,
                 **{name: 2 * size for name, size in VECTOR_HEADS.items()},
                 "class": self.num_classes, "affordance": self.num_affordances}
        fused = nn.Dense(sum(sizes.values()), name="position_heads")(h)
        raw = dict(zip(sizes, jnp.split(fused, np.cumsum(list(sizes.values()))[:-1].tolist(), axis=-1)))

        # geometry (column 0 of position_heads is the SDF mean)
        sdf_raw = raw["sdf"]
        out["sdf_mean"] = sdf_raw[..., 0] * self.position_scale
        out["sdf_sigma"] = _positive(sdf_raw[..., 1]) * self.position_scale
        out["sdf"] = out["sdf_mean"]
        sdf_for_gate = jax.lax.stop_gradient(out["sdf_mean"])
        gate = jax.nn.sigmoid((self.gate_width - sdf_for_gate) / (self.gate_softness * self.gate_width))
        out["material_gate"] = gate

        # isotropic material
        self._lognormal(out, "density", raw["density"], p.density, gate)
        temp = raw["temperature"]
        out["temperature_mean"] = _blend(gate, p.temperature[0] + p.temperature[1] * temp[..., 0], p.temperature[0])
        out["temperature_sigma"] = _blend(gate, p.temperature[1] * _positive(temp[..., 1]), p.temperature[1])
        out["temperature"] = out["temperature_mean"]
        for name in BETA_UPPER:
            self._beta(out, name, raw[name], getattr(p, name), gate)

        # directional material: evaluated per direction; without d, averaged over the 3 axes
        directional = DirectionalBranch(self.width // 2, self.dir_frequencies, self.activation,
                                        name="directional_branch")
        appearance = AppearanceBranch(self.width // 2, self.dir_frequencies, self.activation,
                                      name="appearance_branch")
        if d is None:
            axes = jnp.eye(3, dtype=h.dtype)
            h3 = jnp.broadcast_to(h[..., None, :], (*h.shape[:-1], 3, h.shape[-1]))
            d3 = jnp.broadcast_to(axes, (*h.shape[:-1], 3, 3))
            dir_raw = directional(h3, d3).mean(axis=-2)
            app_raw = appearance(h3, d3).mean(axis=-2)
        else:
            dir_raw = directional(h, d)
            app_raw = appearance(h, d)
        for i, name in enumerate(("friction", "stiffness", "conductivity")):
            self._lognormal(out, name, dir_raw[..., 2 * i:2 * i + 2], getattr(p, name), gate)

        # dynamics (vector / Voigt tensor outputs, mean 0 in the prior)
        for name, size in VECTOR_HEADS.items():
            sigma0 = getattr(p, f"{name}_sigma")
            out[f"{name}_mean"] = _blend(gate, sigma0 * raw[name][..., :size], 0.0)
            out[f"{name}_sigma"] = _blend(gate, sigma0 * _positive(raw[name][..., size:]), sigma0)
            out[name] = out[f"{name}_mean"]

        # appearance (view-dependent, as in NeRF) and semantics: not gated
        out["color"] = jax.nn.sigmoid(app_raw[..., :3])
        out["opacity"] = jax.nn.sigmoid(app_raw[..., 3])
        out["class_logits"] = raw["class"]
        out["affordance_logits"] = raw["affordance"]
        return out

    def _broadcast(self, x, d, t, z):
        if x.shape[-1] != 3:
            raise ValueError(f"BeliefField: x must be [..., 3] positions, got shape {x.shape}")
        if z.shape[-1] != self.latent_dim:
            raise ValueError(f"BeliefField: z has last dim {z.shape[-1]} but latent_dim={self.latent_dim}; "
                             "pass z [..., latent_dim] or change latent_dim")
        shapes = [x.shape[:-1], z.shape[:-1]]
        if d is not None:
            if d.shape[-1] != 3:
                raise ValueError(f"BeliefField: d must be [..., 3] unit directions (or None), got {d.shape}")
            shapes.append(d.shape[:-1])
        if t is not None:
            shapes.append(jnp.shape(t))
        batch = jnp.broadcast_shapes(*shapes)
        x = jnp.broadcast_to(x, (*batch, 3))
        z = jnp.broadcast_to(z, (*batch, self.latent_dim))
        t = jnp.zeros(batch, x.dtype) if t is None else jnp.broadcast_to(jnp.asarray(t, x.dtype), batch)
        if d is not None:
            d = jnp.broadcast_to(d, (*batch, 3))
            d = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        return x, d, t, z

    def _trunk(self, x, t, z):
        inputs = jnp.concatenate([fourier_features(x / self.position_scale, self.pos_frequencies),
                                  fourier_features(t[..., None], self.time_frequencies), z], axis=-1)
        skip = self.depth // 2 if self.skip_layer is None else self.skip_layer
        h = inputs
        for i in range(self.depth):
            if i == skip and i > 0:
                h = jnp.concatenate([h, inputs], axis=-1)
            h = self._act(nn.Dense(self.width, name=f"trunk_{i}")(h))
        return h

    def _lognormal(self, out, name, raw, prior, gate):
        median, log_sigma = prior
        # raw 0 -> prior median and sigma: an untrained head starts at the prior, not at exp(0)
        log_mean = math.log(median) + log_sigma * raw[..., 0]
        sigma = log_sigma * _positive(raw[..., 1] + 0.5413)  # softplus(0.5413) = 1
        out[f"{name}_log_mean"] = _blend(gate, log_mean, math.log(median))
        out[f"{name}_log_sigma"] = _blend(gate, sigma, log_sigma)
        out[name] = jnp.exp(out[f"{name}_log_mean"])

    def _beta(self, out, name, raw, prior, gate):
        alpha = 1.0 + _positive(raw[..., 0] + math.log(math.expm1(prior[0] - 1.0)))
        beta = 1.0 + _positive(raw[..., 1] + math.log(math.expm1(prior[1] - 1.0)))
        out[f"{name}_alpha"] = _blend(gate, alpha, prior[0])
        out[f"{name}_beta"] = _blend(gate, beta, prior[1])
        a, b = out[f"{name}_alpha"], out[f"{name}_beta"]
        out[name] = BETA_UPPER[name] * a / (a + b)


class DirectionalBranch(nn.Module):
    """(h, d) -> raw (log_mean, log_sigma) pairs of friction, stiffness, conductivity."""
    width: int
    dir_frequencies: int
    activation: str = "silu"

    @nn.compact
    def __call__(self, h: jax.Array, d: jax.Array) -> jax.Array:
        act = _ACTIVATIONS[self.activation]
        y = jnp.concatenate([h, fourier_features(d, self.dir_frequencies)], axis=-1)
        y = act(nn.Dense(self.width)(y))
        y = act(nn.Dense(self.width)(y))
        return nn.Dense(6)(y)


class AppearanceBranch(nn.Module):
    """(h, d) -> raw colour (3) and opacity (1)."""
    width: int
    dir_frequencies: int
    activation: str = "silu"

    @nn.compact
    def __call__(self, h: jax.Array, d: jax.Array) -> jax.Array:
        act = _ACTIVATIONS[self.activation]
        y = jnp.concatenate([h, fourier_features(d, self.dir_frequencies)], axis=-1)
        return nn.Dense(4)(act(nn.Dense(self.width)(y)))


@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """BeliefField sizes for configs (the seed's by default): Experiment D's `field:` and the
    pipeline's `field:` keys."""
    latent_dim: int | None = None  # None: the encoder's latent_dim in the pipeline, 128 in Experiment D
    width: int = 256
    depth: int = 6
    pos_frequencies: int = 6
    dir_frequencies: int = 4
    time_frequencies: int = 2
    num_classes: int = 32
    position_scale: float = 0.1
    gate_width: float = 0.01
    activation: str = "silu"

    def build(self, default_latent_dim: int = 128) -> BeliefField:
        return BeliefField(**(dataclasses.asdict(self) | {"latent_dim": self.latent_dim or default_latent_dim}))


@functools.lru_cache(maxsize=16)
def _jitted_init(field: BeliefField):
    # jitted and cached per field: eager init dispatches every op one by one, and a fresh
    # jax.jit per call would recompile (seconds on CPU each time)
    return jax.jit(field.init)


def init_field(field: BeliefField, rng: jax.Array) -> dict:
    """Variables of `field` (pass them as `variables` / `params` to the functions below)."""
    x = jnp.zeros((1, 3))
    return _jitted_init(field)(rng, x, jnp.array([[0.0, 0.0, 1.0]]), jnp.zeros((1,)), jnp.zeros((1, field.latent_dim)))


# ----------------------------------------------------------------------------------------------
# Derived geometry. `apply_fn(params, x, d, t, z) -> dict` with "sdf_mean"; `BeliefField(...).apply`
# with `params` = the variables dict from `init_field` fits, and so does any analytic stand-in.
# ----------------------------------------------------------------------------------------------

def _point_sdf(apply_fn: FieldApply, params, z: jax.Array) -> Callable[[jax.Array], jax.Array]:
    up = jnp.array([0.0, 0.0, 1.0])  # d, t do not reach the SDF; fixed values keep shapes simple
    return lambda p: apply_fn(params, p, up, jnp.zeros(()), z)["sdf_mean"]


def _over_points(fn, x: jax.Array, z: jax.Array, out_tail: tuple[int, ...]) -> jax.Array:
    batch = jnp.broadcast_shapes(x.shape[:-1], z.shape[:-1])
    xs = jnp.broadcast_to(x, (*batch, 3)).reshape(-1, 3)
    zs = jnp.broadcast_to(z, (*batch, z.shape[-1])).reshape(-1, z.shape[-1])
    return jax.vmap(fn)(xs, zs).reshape(*batch, *out_tail)


def sdf_gradient(apply_fn: FieldApply, params, x: jax.Array, z: jax.Array) -> jax.Array:
    """d sdf_mean / dx at x [..., 3] (z broadcasts): [..., 3]."""
    return _over_points(lambda p, zi: jax.grad(_point_sdf(apply_fn, params, zi))(p), x, z, (3,))


def sdf_normal(apply_fn: FieldApply, params, x: jax.Array, z: jax.Array) -> jax.Array:
    """Outward unit normal grad(sdf_mean) / |grad(sdf_mean)| at x [..., 3]: [..., 3].

    Undefined where the gradient vanishes (medial axis, untrained regions): those points get
    the gradient divided by 1e-9 rather than NaN, so check `sdf_gradient` norms if it matters.
    """
    g = sdf_gradient(apply_fn, params, x, z)
    return g / jnp.maximum(jnp.linalg.norm(g, axis=-1, keepdims=True), 1e-9)


def sdf_curvature(apply_fn: FieldApply, params, x: jax.Array, z: jax.Array) -> jax.Array:
    """Laplacian of sdf_mean at x [..., 3]: [...].

    For an exact SDF the Laplacian on the zero level set is the sum of principal curvatures
    k1 + k2 = 2 H (twice the mean curvature; 2 / r on a sphere of radius r, positive for convex
    surfaces). Computed as the trace of the forward-over-reverse Hessian.
    """
    def laplacian(p, zi):
        return jnp.trace(jax.hessian(_point_sdf(apply_fn, params, zi))(p))
    return _over_points(laplacian, x, z, ())


def sdf_loss(field_apply: FieldApply, params, z: jax.Array, points: jax.Array, true_sdf: jax.Array,
             clamp: float | None = None) -> jax.Array:
    """Mean squared error of the field's sdf_mean against true SDF values (m^2).

    field_apply(params, x, d, t, z) as above; z [..., latent_dim] broadcasts against points
    [..., 3]; true_sdf [...]. With `clamp` (m) both sides are clipped to [-clamp, clamp] first
    (DeepSDF's truncation: spend capacity near the surface). Differentiable in params and z.
    """
    up = jnp.array([0.0, 0.0, 1.0])  # the SDF ignores d; a fixed one skips the 3-axis average
    return sdf_error(field_apply(params, points, up, None, z)["sdf_mean"], true_sdf, clamp)


def sdf_error(pred_sdf: jax.Array, true_sdf: jax.Array, clamp: float | None = None) -> jax.Array:
    """`sdf_loss` on SDF values already predicted (for a caller that reads other heads of the
    same field pass too)."""
    if pred_sdf.shape != true_sdf.shape:
        raise ValueError(f"sdf_loss: predicted sdf has shape {pred_sdf.shape} but true_sdf {true_sdf.shape}; "
                         "points [..., 3] and true_sdf [...] must share leading axes")
    if clamp is not None:
        pred_sdf, true_sdf = jnp.clip(pred_sdf, -clamp, clamp), jnp.clip(true_sdf, -clamp, clamp)
    return jnp.mean((pred_sdf - true_sdf) ** 2)


def lognormal_terms(log_mean: jax.Array, log_sigma: jax.Array, target: jax.Array,
                    weight: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """(log-space squared error, NLL of the sigma with the mean held fixed) of a log-normal head
    against positive targets, averaged (with `weight` [...] if given). The stop-gradient lets the
    uncertainty head learn without pulling the mean."""
    err = jnp.log(target) - log_mean
    nll = jnp.log(log_sigma) + 0.5 * (jax.lax.stop_gradient(err) / log_sigma) ** 2
    if weight is None:
        return jnp.mean(err**2), jnp.mean(nll)
    total = jnp.maximum(jnp.sum(weight), 1.0)
    return jnp.sum(weight * err**2) / total, jnp.sum(weight * nll) / total

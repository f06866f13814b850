"""Experiment D: train the belief field on MJX/analytic ground truth for three objects.

The seed's three objects (a wood block, a rubber ball, a metal cylinder) get one learned latent
each (an auto-decoder, as in DeepSDF: the latents are parameters optimised with the field). Every
step draws fresh points in each object's frame:

* near-surface points: uniform points projected onto the true surface (x - sdf(x) grad sdf(x)),
  then jittered by N(0, near_sigma^2) per axis; the SDF target is the exact analytic SDF there;
* uniform points in the cube [-extent, extent]^3 (the far field, so the zero level set has no
  spurious islands);
* surface points (the projections themselves) and interior points, with random directions d,
  where the density and friction heads regress the catalogue values (`tabletop/materials.py`).

Losses: SDF MSE measured in units of `sdf_unit` (1 cm), log-space MSE of density and friction,
Gaussian NLL of `sdf_sigma` and log-normal NLL of the material sigmas against a stop-gradient
mean (so the uncertainty heads learn without pulling the means), and DeepSDF's latent L2.

Evaluation (after training, on points never trained on): SDF MAE on the held-out cross-section
y = slice_offset (a grid, the whole slice and the 1 cm band around the surface), friction and
density estimates at fresh surface points vs the catalogue, mass = (volume of sdf_mean < 0 on a
grid) x density, autodiff normal error against the analytic normal 3 mm outside the surface, and that the far field
returns the prior. Written to out_dir: neural_field.json, convergence.png, sdf_slices.png and
field_params.msgpack (field variables + latents; `query.FieldBeliefs.load` reads it back).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjxlab.tasks.field_graph import field as field_lib
from mjxlab.tasks.tabletop import materials, sdf as sdf_lib
from mjxlab.tasks.tabletop.experiments.common import subplots, write_json

SUPERVISED = ("sdf", "density", "friction")  # what this experiment trains; see field.HEAD_SUPERVISION


@dataclasses.dataclass(frozen=True)
class Config:
    field: field_lib.FieldConfig = field_lib.FieldConfig()
    # the three objects (MuJoCo size convention, metres) and their catalogue materials
    block_half: tuple[float, float, float] = (0.03, 0.02, 0.025)
    block_material: str = "wood"
    ball_radius: float = 0.03
    ball_material: str = "rubber"
    cylinder_radius: float = 0.025
    cylinder_half_height: float = 0.04
    cylinder_material: str = "steel"
    # training
    steps: int = 4000
    log_every: int = 100
    near_points: int = 1024  # per object per step
    uniform_points: int = 256
    surface_points: int = 256
    interior_points: int = 128  # uniform in the object's bounding box (the deep inside, for mass)
    near_sigma: float = 0.004  # m
    extent: float = 0.08  # half side of the sampling cube (m)
    learning_rate: float = 1e-3
    final_lr_fraction: float = 0.05  # cosine decay to this fraction
    sdf_unit: float = 0.01  # m: the SDF loss counts errors in cm
    material_weight: float = 1.0
    uncertainty_weight: float = 0.05
    latent_reg: float = 1e-4
    seed: int = 0
    # evaluation
    slice_offset: float = 0.004  # held-out cross-section y = slice_offset (object frame)
    slice_resolution: int = 96
    volume_resolution: int = 48
    eval_surface_points: int = 1024
    max_sdf_mae_mm: float = 2.0  # pass criteria (1 cm surface band of the held-out slice)
    max_material_rel_err: float = 0.05


OBJECT_NAMES = ("wood_block", "rubber_ball", "metal_cylinder")


def object_table(cfg: Config) -> dict[str, jax.Array]:
    """Shapes, sizes and true materials of the three objects as arrays [3, ...]."""
    mats = [materials.by_name(m) for m in (cfg.block_material, cfg.ball_material, cfg.cylinder_material)]
    size = np.array([cfg.block_half, (cfg.ball_radius, 0.0, 0.0), (cfg.cylinder_radius, cfg.cylinder_half_height, 0.0)],
                    np.float32)
    if cfg.extent < 1.5 * np.abs(size).max():
        raise ValueError(f"extent={cfg.extent} m is too small for objects up to {np.abs(size).max()} m; "
                         "make it at least 1.5x the largest half-size")
    return {"shape": jnp.array([sdf_lib.BOX, sdf_lib.SPHERE, sdf_lib.CYLINDER], jnp.int32),
            "size": jnp.asarray(size),
            "density": jnp.array([m.density for m in mats], jnp.float32),
            "friction": jnp.array([m.friction for m in mats], jnp.float32)}


def true_sdf(shape, size, points):
    return jax.vmap(lambda p: sdf_lib.sdf_local(shape, size, p))(points)


def true_normal(shape, size, points):
    # not sdf.normal_local: its autodiff normal is NaN inside boxes and cylinders
    return jax.vmap(lambda p: sdf_lib.normal_local(shape, size, p))(points)


def bounding_half_extents(shape, size):
    r = size[0]
    return jnp.select([shape == sdf_lib.BOX, shape == sdf_lib.SPHERE], [size, jnp.stack([r, r, r])],
                      jnp.stack([r, r, size[1]]))


def sample_points(key, shape, size, cfg: Config):
    """(near [M,3], uniform [U,3] + interior [I,3], material points [S+I,3] (surface, then the
    interior ones inside the object), directions [S+I,3]) for one object."""
    k_base, k_noise, k_uni, k_dir, k_pick, k_in = jax.random.split(key, 6)
    base = jax.random.uniform(k_base, (cfg.near_points, 3), minval=-cfg.extent, maxval=cfg.extent)
    surface = base - true_sdf(shape, size, base)[:, None] * true_normal(shape, size, base)
    near = surface + cfg.near_sigma * jax.random.normal(k_noise, surface.shape)
    uniform = jax.random.uniform(k_uni, (cfg.uniform_points, 3), minval=-cfg.extent, maxval=cfg.extent)
    box = 1.1 * bounding_half_extents(shape, size)
    interior = jax.random.uniform(k_in, (cfg.interior_points, 3), minval=-box, maxval=box)
    uniform = jnp.concatenate([uniform, interior])
    pick = jax.random.choice(k_pick, cfg.near_points, (cfg.surface_points,), replace=cfg.surface_points > cfg.near_points)
    # material is uniform inside each object: supervise the interior too (outside-box samples
    # are snapped onto the surface so every material point is on or inside the object)
    inside = jnp.where((true_sdf(shape, size, interior) <= 0)[:, None], interior,
                       interior - true_sdf(shape, size, interior)[:, None] * true_normal(shape, size, interior))
    material_pts = jnp.concatenate([surface[pick], inside])
    dirs = jax.random.normal(k_dir, material_pts.shape)
    return near, uniform, material_pts, dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)


def object_losses(apply_fn, variables, z, key, obj, cfg: Config) -> dict[str, jax.Array]:
    near, uniform, surface, dirs = sample_points(key, obj["shape"], obj["size"], cfg)
    pts = jnp.concatenate([near, uniform])
    target = true_sdf(obj["shape"], obj["size"], pts)
    geo = apply_fn(variables, pts, jnp.array([0.0, 0.0, 1.0]), None, z)
    err = (geo["sdf_mean"] - target) / cfg.sdf_unit
    sig = geo["sdf_sigma"] / cfg.sdf_unit
    sdf_nll = jnp.mean(jnp.log(sig) + 0.5 * (jax.lax.stop_gradient(err) / sig) ** 2)
    mat = apply_fn(variables, surface, dirs, None, z)
    dens, dens_nll = field_lib.lognormal_terms(mat["density_log_mean"], mat["density_log_sigma"], obj["density"])
    fric, fric_nll = field_lib.lognormal_terms(mat["friction_log_mean"], mat["friction_log_sigma"], obj["friction"])
    return {"sdf": jnp.mean(err**2), "density": dens, "friction": fric, "nll": sdf_nll + dens_nll + fric_nll}


def make_loss(field: field_lib.BeliefField, cfg: Config):
    """(trainable, key, objects) -> (total, parts): fresh samples for every object each call."""
    def loss_fn(trainable, key, objects):
        keys = jax.random.split(key, objects["shape"].shape[0])
        per = jax.vmap(lambda z, k, o: object_losses(field.apply, trainable["field"], z, k, o, cfg))(
            trainable["latents"], keys, objects)
        parts = {k: jnp.mean(v) for k, v in per.items()}
        parts["latent"] = jnp.mean(trainable["latents"] ** 2)
        regression = parts["sdf"] + cfg.material_weight * (parts["density"] + parts["friction"])
        total = regression + cfg.uncertainty_weight * parts["nll"] + cfg.latent_reg * parts["latent"]
        # the NLL terms go negative as sigmas shrink; `regression` is the positive curve to watch
        return total, {"total": total, "regression": regression, **parts}

    return loss_fn


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    schedule = optax.cosine_decay_schedule(cfg.learning_rate, max(cfg.steps, 1), alpha=cfg.final_lr_fraction)
    return optax.adam(schedule)


def init_trainable(field: field_lib.BeliefField, key) -> dict:
    k_field, k_lat = jax.random.split(key)
    latents = 0.01 * jax.random.normal(k_lat, (len(OBJECT_NAMES), field.latent_dim))
    return {"field": field_lib.init_field(field, k_field), "latents": latents}


def make_train_chunk(field: field_lib.BeliefField, cfg: Config, n_steps: int):
    """(trainable, opt_state, key, objects) -> same after n_steps updates, plus mean loss parts."""
    loss_fn = make_loss(field, cfg)
    opt = make_optimizer(cfg)

    def chunk(trainable, opt_state, key, objects):
        def update(carry, k):
            trainable, opt_state = carry
            (_, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable, k, objects)
            updates, opt_state = opt.update(grads, opt_state, trainable)
            return (optax.apply_updates(trainable, updates), opt_state), parts

        (trainable, opt_state), parts = jax.lax.scan(update, (trainable, opt_state), jax.random.split(key, n_steps))
        return trainable, opt_state, jax.tree.map(jnp.mean, parts)

    return chunk


def slice_grid(cfg: Config) -> jax.Array:
    """[R, R, 3] points of the held-out plane y = slice_offset (rows z, columns x)."""
    a = jnp.linspace(-cfg.extent, cfg.extent, cfg.slice_resolution)
    X, Z = jnp.meshgrid(a, a)
    return jnp.stack([X, jnp.full_like(X, cfg.slice_offset), Z], -1)


def make_slice_eval(field: field_lib.BeliefField, cfg: Config):
    grid = slice_grid(cfg).reshape(-1, 3)

    def evaluate(trainable, objects):
        def one(z, shape, size):
            pred = field.apply(trainable["field"], grid, jnp.array([0.0, 0.0, 1.0]), None, z)["sdf_mean"]
            true = true_sdf(shape, size, grid)
            err = jnp.abs(pred - true)
            band = jnp.abs(true) < 0.01
            return pred, true, jnp.mean(err), jnp.sum(err * band) / jnp.maximum(band.sum(), 1)
        return jax.vmap(one)(trainable["latents"], objects["shape"], objects["size"])

    return evaluate


@functools.lru_cache(maxsize=4)
def jitted_slice_eval(cfg: Config):
    """One compiled slice evaluation per config (training curves and the final report share it)."""
    return jax.jit(make_slice_eval(cfg.field.build(), cfg))


def make_material_eval(field: field_lib.BeliefField, cfg: Config):
    """Held-out estimates per object: friction, density, volume, mass, normal error, far-field prior."""
    a = (jnp.arange(cfg.volume_resolution) + 0.5) / cfg.volume_resolution * 2 * cfg.extent - cfg.extent
    vol_grid = jnp.stack(jnp.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)
    cell = (2 * cfg.extent / cfg.volume_resolution) ** 3
    up = jnp.array([0.0, 0.0, 1.0])

    def evaluate(trainable, objects, key):
        def one(z, shape, size, k):
            _, _, surface, dirs = sample_points(k, shape, size, dataclasses.replace(
                cfg, surface_points=cfg.eval_surface_points, near_points=max(cfg.near_points, cfg.eval_surface_points),
                interior_points=0))
            out = field.apply(trainable["field"], surface, dirs, None, z)
            inside = field.apply(trainable["field"], vol_grid, up, None, z)
            is_in = inside["sdf_mean"] < 0
            volume = jnp.sum(is_in) * cell
            density_inside = jnp.exp(jnp.sum(inside["density_log_mean"] * is_in) / jnp.maximum(is_in.sum(), 1))
            # normals 3 mm outside: on a box edge the true normal is undefined (projected samples
            # pile up there), off the surface the exact SDF's gradient is unique
            shell = surface + 0.003 * true_normal(shape, size, surface)
            normals = field_lib.sdf_normal(field.apply, trainable["field"], shell, z)
            cos = jnp.clip(jnp.sum(normals * true_normal(shape, size, shell), -1), -1.0, 1.0)
            far = vol_grid[jnp.argsort(-true_sdf(shape, size, vol_grid))[:64]]  # the cube's corners
            far_out = field.apply(trainable["field"], far, up, None, z)
            return {
                "friction": jnp.exp(jnp.mean(out["friction_log_mean"])),
                "friction_log_sigma": jnp.mean(out["friction_log_sigma"]),
                "density": jnp.exp(jnp.mean(out["density_log_mean"])),
                "density_log_sigma": jnp.mean(out["density_log_sigma"]),
                "volume": volume, "mass": volume * density_inside,
                "normal_err_deg": jnp.degrees(jnp.mean(jnp.arccos(cos))),
                "far_gate_max": jnp.max(far_out["material_gate"]),
                "far_friction": jnp.exp(jnp.mean(far_out["friction_log_mean"])),
            }
        keys = jax.random.split(key, objects["shape"].shape[0])
        return jax.vmap(one)(trainable["latents"], objects["shape"], objects["size"], keys)

    return evaluate


def true_volume(shape: int, size: np.ndarray) -> float:
    if shape == sdf_lib.BOX:
        return float(8 * size[0] * size[1] * size[2])
    if shape == sdf_lib.SPHERE:
        return float(4 / 3 * math.pi * size[0] ** 3)
    return float(math.pi * size[0] ** 2 * 2 * size[1])


def train(cfg: Config, progress=None, track_slices: bool = True) -> tuple[dict, list[dict], field_lib.BeliefField]:
    """Train the field; returns (trainable, log rows, field). `progress(row)` is called per chunk;
    `track_slices` adds the held-out slice MAE to every row (one more compiled program)."""
    if cfg.steps % cfg.log_every:
        raise ValueError(f"steps={cfg.steps} must be a multiple of log_every={cfg.log_every}")
    field = cfg.field.build()
    objects = object_table(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    key, k_init = jax.random.split(key)
    trainable = init_trainable(field, k_init)
    opt_state = jax.jit(make_optimizer(cfg).init)(trainable)
    chunk = jax.jit(make_train_chunk(field, cfg, cfg.log_every))
    slice_eval = jitted_slice_eval(cfg)
    log = []
    for i in range(cfg.steps // cfg.log_every):
        key, k = jax.random.split(key)
        trainable, opt_state, parts = chunk(trainable, opt_state, k, objects)
        row = {"step": (i + 1) * cfg.log_every, **{k: float(v) for k, v in parts.items()}}
        if track_slices:
            mae_band = slice_eval(trainable, objects)[3]
            row |= {f"slice_mae_mm_{n}": float(1e3 * m) for n, m in zip(OBJECT_NAMES, mae_band)}
        log.append(row)
        if progress:
            progress(row)
    return trainable, log, field


def run(cfg: Config, out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainable, log, field = train(cfg, progress=lambda r: print(
        f"step {r['step']:6d}  loss {r['total']:.4g}  regression {r['regression']:.4g}  sdf {r['sdf']:.3g}  density {r['density']:.3g}  friction {r['friction']:.3g}"))
    objects = object_table(cfg)
    pred, true, mae, mae_band = jax.device_get(jitted_slice_eval(cfg)(trainable, objects))
    est = jax.device_get(jax.jit(make_material_eval(field, cfg))(trainable, objects, jax.random.PRNGKey(cfg.seed + 1)))
    shapes, sizes = np.asarray(objects["shape"]), np.asarray(objects["size"])
    per_object = {}
    for i, name in enumerate(OBJECT_NAMES):
        dens_t, fric_t = float(objects["density"][i]), float(objects["friction"][i])
        vol_t = true_volume(int(shapes[i]), sizes[i])
        per_object[name] = {
            "sdf_mae_slice_mm": float(1e3 * mae[i]), "sdf_mae_surface_band_mm": float(1e3 * mae_band[i]),
            "friction_true": fric_t, "friction_est": float(est["friction"][i]),
            "friction_rel_err": abs(float(est["friction"][i]) / fric_t - 1),
            "friction_log_sigma": float(est["friction_log_sigma"][i]),
            "density_true": dens_t, "density_est": float(est["density"][i]),
            "density_rel_err": abs(float(est["density"][i]) / dens_t - 1),
            "density_log_sigma": float(est["density_log_sigma"][i]),
            "mass_true_kg": dens_t * vol_t, "mass_est_kg": float(est["mass"][i]),
            "mass_rel_err": abs(float(est["mass"][i]) / (dens_t * vol_t) - 1),
            "normal_err_deg": float(est["normal_err_deg"][i]),
            "far_field_gate_max": float(est["far_gate_max"][i]), "far_field_friction": float(est["far_friction"][i]),
        }
    first, last = log[0], log[-1]
    worst = lambda k: max(v[k] for v in per_object.values())  # noqa: E731
    metrics = {
        "sdf_mae_slice_mm": float(1e3 * np.mean(mae)),
        "sdf_mae_surface_band_mm": float(1e3 * np.mean(mae_band)),
        "friction_rel_err_max": worst("friction_rel_err"), "density_rel_err_max": worst("density_rel_err"),
        "mass_rel_err_max": worst("mass_rel_err"), "normal_err_deg_3mm_out": float(np.mean(est["normal_err_deg"])),
        "far_field_returns_prior": bool(worst("far_field_gate_max") < 1e-3),
        "regression_loss_first": first["regression"], "regression_loss_final": last["regression"],
        "loss_final": last["total"],
        **{f"{n}_{k}": v for n, o in per_object.items() for k, v in o.items()
           if k in ("sdf_mae_surface_band_mm", "friction_est", "density_est", "mass_est_kg")},
        "supervised_heads": list(SUPERVISED),
        "unsupervised_heads": list(field_lib.UNSUPERVISED_HEADS),
    }
    metrics["pass"] = bool(metrics["sdf_mae_surface_band_mm"] <= cfg.max_sdf_mae_mm
                           and metrics["friction_rel_err_max"] <= cfg.max_material_rel_err
                           and metrics["density_rel_err_max"] <= cfg.max_material_rel_err)
    _plot_convergence(log, out_dir / "convergence.png")
    _plot_slices(cfg, pred, true, out_dir / "sdf_slices.png")
    (out_dir / "field_params.msgpack").write_bytes(flax.serialization.to_bytes(jax.device_get(trainable)))
    (out_dir / "field_config.json").write_text(json.dumps(dataclasses.asdict(cfg.field) | {"latent_dim": field.latent_dim}, indent=1))
    write_json(out_dir / "neural_field.json", {"config": dataclasses.asdict(cfg), "metrics": metrics,
                                                "objects": per_object, "curves": log,
                                                "head_supervision": field_lib.HEAD_SUPERVISION})
    metrics["files"] = ["neural_field.json", "convergence.png", "sdf_slices.png", "field_params.msgpack", "field_config.json"]
    return metrics


def _plot_convergence(log: list[dict], path: Path) -> None:
    steps = [r["step"] for r in log]
    fig, ax = subplots(1, 2, figsize=(11, 4))
    for k, label in (("regression", "SDF + material regression"), ("sdf", "SDF MSE (cm^2)"), ("density", "log density MSE"),
                     ("friction", "log friction MSE")):
        ax[0].semilogy(steps, [r[k] for r in log], label=label)
    ax[0].set(xlabel="step", ylabel="training loss (chunk mean)", title="losses")
    ax[0].legend()
    for name in OBJECT_NAMES:
        ax[1].semilogy(steps, [r[f"slice_mae_mm_{name}"] for r in log], label=name)
    ax[1].set(xlabel="step", ylabel="MAE (mm)", title="held-out slice SDF MAE (1 cm surface band)")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _plot_slices(cfg: Config, pred, true, path: Path) -> None:
    R = cfg.slice_resolution
    ext = [-cfg.extent * 100, cfg.extent * 100, -cfg.extent * 100, cfg.extent * 100]  # cm
    fig, ax = subplots(len(OBJECT_NAMES), 3, figsize=(11, 3.4 * len(OBJECT_NAMES)))
    lim = float(np.abs(true).max()) * 100
    for i, name in enumerate(OBJECT_NAMES):
        t, p = true[i].reshape(R, R) * 100, pred[i].reshape(R, R) * 100
        for j, (img, title, cmap, vmin, vmax) in enumerate((
                (t, f"{name}: true SDF (cm)", "RdBu", -lim, lim), (p, "predicted sdf_mean (cm)", "RdBu", -lim, lim),
                (np.abs(p - t) * 10, "|error| (mm)", "magma", 0, None))):
            im = ax[i, j].imshow(img, origin="lower", extent=ext, cmap=cmap, vmin=vmin, vmax=vmax)
            if j < 2:
                ax[i, j].contour(img, levels=[0.0], colors="k", extent=ext, linewidths=1)
            ax[i, j].set(title=title, xlabel="x (cm)", ylabel="z (cm)")
            fig.colorbar(im, ax=ax[i, j], fraction=0.046)
    fig.suptitle(f"held-out cross-section y = {cfg.slice_offset * 100:.1f} cm (object frame)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)

"""Section 6: the certified image-vs-state benchmark on calibration pushes.

Each episode is a cube of random mass, friction and colour pushed once with a calibration
force f_c in MJX; the target is its displacement at a query force f_q (also MJX). The
observation O = (I_pre, I_post, K, T, f_c) comes from one RGB-D-segmentation camera. The image
branch sees pooled RGB of I_pre and I_post (+ f_c); the structured branch sees
S = r(O) = (p_pre, p_post, u) (+ f_c), where p is the back-projected centroid of the object's
segment using the depth, K and T, and u = (p_post - p_pre) . e_x / f_c. Both feed the same
norm-bounded linear probe (same loss, optimiser, steps, splits). Training uses the `front`
camera only; the test episodes are seen from `top` and `angle1`. Certification (see
docs/tabletop/fairness_and_certification.md): one-sided paired-bootstrap 95% lower bound of the OOD MAE gap
> 0, relative reduction rho >= rho_min, and a positive gap in every seed. A small CNN trained on
the same images is reported beside the linear image probe.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjxlab.tasks.tabletop import physics, render, scenes, sdf
from mjxlab.tasks.tabletop.experiments.common import subplots, write_csv, write_json

TEST_CAMERAS = ("top", "angle1")


@dataclasses.dataclass(frozen=True)
class Config:
    n_episodes: int = 2000
    image_size: int = 64
    seeds: tuple[int, ...] = (0, 1, 2)
    mass_range: tuple[float, float] = (0.2, 1.0)  # every slide stays inside all three views
    mu_range: tuple[float, float] = (0.3, 0.6)
    calib_force: tuple[float, float] = (3.0, 6.0)
    query_force: float = 6.0
    position_jitter: float = 0.03  # m, start position of the cube
    pool: int = 8  # pooled RGB resolution of the image branch
    split: tuple[float, float] = (0.6, 0.2)  # train, val (rest = test)
    probe_bound: float = 10.0  # ||w||_2 <= B, in standardised feature units
    probe_steps: int = 800
    probe_lr: float = 0.03
    bootstrap: int = 4000
    rho_min: float = 0.2
    cnn_steps: int = 400
    cnn_lr: float = 1e-3
    cnn_width: int = 16
    shuffle_states: bool = False  # control: feed the structured branch states of other episodes
    push: physics.PushConfig = physics.PushConfig(horizon=0.8)


# ----------------------------------------------------------------------------- data

def _cube(pos, colour, side):
    one = lambda x: jnp.asarray([x])
    return scenes.Objects(shape=one(sdf.BOX), size=jnp.full((1, 3), side / 2), pos=pos[None], quat=jnp.array([[1.0, 0, 0, 0]]),
                          exists=one(True), material=one(0), colour=colour[None], support=one(scenes.TABLE_SUPPORT),
                          mass=one(1.0), friction=one(0.5), restitution=one(0.5), crush_force=one(jnp.inf))


@functools.lru_cache(maxsize=4)
def _renderer(image_size: int, side: float):
    """One jitted, vmapped RGB-D-segmentation render of the three cameras (compiled once)."""
    cams = [render.named_camera(c, image_size, image_size) for c in ("front",) + TEST_CAMERAS]

    def views(pos, col):
        return [render.render(_cube(pos, col, side), c) for c in cams]  # [(rgb, depth, seg)] x 3

    return cams, jax.jit(jax.vmap(views))


def make_dataset(cfg: Config, seed: int) -> dict:
    """Episodes of one seed. Cached: the shuffled-state control reuses the very same episodes
    (`shuffle_states` does not enter the data), so the two runs differ only in that switch."""
    return _make_dataset(dataclasses.replace(cfg, shuffle_states=False), seed)


@functools.lru_cache(maxsize=8)
def _make_dataset(cfg: Config, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n = cfg.n_episodes
    mass = np.exp(rng.uniform(*np.log(cfg.mass_range), n))
    mu = rng.uniform(*cfg.mu_range, n)
    f_c = rng.uniform(*cfg.calib_force, n)
    colour = rng.uniform(0.1, 0.95, (n, 3))
    side = cfg.push.side
    p0 = np.stack([rng.uniform(-1, 1, n) * cfg.position_jitter, rng.uniform(-1, 1, n) * cfg.position_jitter, np.full(n, side / 2)], -1)
    forces = np.stack([f_c, np.full(n, cfg.query_force)], -1)
    disp, _ = physics.push_batch(cfg.push, mass[:, None], mu[:, None], forces)
    disp = np.asarray(disp)
    p1 = p0 + np.stack([disp[:, 0], 0 * disp[:, 0], 0 * disp[:, 0]], -1)
    cams, rgbd = _renderer(cfg.image_size, side)
    pre, post = rgbd(jnp.asarray(p0), jnp.asarray(colour)), rgbd(jnp.asarray(p1), jnp.asarray(colour))
    order = rng.permutation(n)
    n_tr, n_va = int(cfg.split[0] * n), int(cfg.split[1] * n)
    return {"mass": mass, "mu": mu, "f_c": f_c, "y": disp[:, 1], "calib_disp": disp[:, 0], "cams": cams,
            "pre": pre, "post": post, "train": order[:n_tr], "val": order[n_tr:n_tr + n_va], "test": order[n_tr + n_va:]}


def state_features(pre, post, cam, f_c):
    """S = r(O): segment centroids back-projected with K and T, and mobility u (per episode)."""
    def one(rgb0, d0, s0, rgb1, d1, s1):
        p0, _ = render.segment_centroid(d0, s0, cam, render.OBJECT0)
        p1, _ = render.segment_centroid(d1, s1, cam, render.OBJECT0)
        return p0, p1

    p0, p1 = jax.vmap(one)(*pre, *post)
    u = (p1[:, 0] - p0[:, 0]) / f_c
    return jnp.concatenate([p0, p1, u[:, None], f_c[:, None]], -1)


def image_features(pre, post, f_c, pool: int):
    def pooled(rgb):
        B, H, W, C = rgb.shape
        return rgb.reshape(B, pool, H // pool, pool, W // pool, C).mean((2, 4)).reshape(B, -1)

    return jnp.concatenate([pooled(pre[0]), pooled(post[0]), f_c[:, None]], -1)


# ----------------------------------------------------------------------------- learners

@functools.partial(jax.jit, static_argnums=0)
def fit_probe(cfg: Config, x, y, key):
    """Norm-bounded linear probe: projected Adam on squared error (identical for both branches)."""
    w = jax.random.normal(key, (x.shape[1],)) * 0.01
    params = {"w": w, "b": jnp.zeros(())}
    opt = optax.adam(cfg.probe_lr)

    def loss(p):
        return jnp.mean((x @ p["w"] + p["b"] - y) ** 2)

    def step(carry, _):
        p, s = carry
        g = jax.grad(loss)(p)
        upd, s = opt.update(g, s, p)
        p = optax.apply_updates(p, upd)
        nrm = jnp.linalg.norm(p["w"])
        p = {**p, "w": p["w"] * jnp.minimum(1.0, cfg.probe_bound / jnp.maximum(nrm, 1e-12))}
        return (p, s), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=cfg.probe_steps)
    return params


class SmallCNN(nn.Module):
    width: int = 16

    @nn.compact
    def __call__(self, img, f_c):
        x = img
        for k in (1, 2, 4):
            x = nn.relu(nn.Conv(self.width * k, (3, 3), strides=(2, 2))(x))
        x = x.mean((1, 2))
        x = jnp.concatenate([x, f_c[:, None]], -1)
        return nn.Dense(1)(nn.relu(nn.Dense(64)(x)))[:, 0]


@functools.partial(jax.jit, static_argnums=0)
def _train_cnn(cfg: Config, imgs, f_c, y, key):
    """Compiled once per config and data shape (all seeds and both benchmark runs share it)."""
    model = SmallCNN(cfg.cnn_width)
    params = model.init(key, imgs[:2], f_c[:2])
    opt = optax.adam(cfg.cnn_lr)

    def loss(p, idx):
        return jnp.mean((model.apply(p, imgs[idx], f_c[idx]) - y[idx]) ** 2)

    def step(carry, k):
        p, s = carry
        idx = jax.random.randint(k, (min(64, imgs.shape[0]),), 0, imgs.shape[0])
        g = jax.grad(loss)(p, idx)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), None

    (p, _), _ = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, cfg.cnn_steps))
    return p


def fit_cnn(cfg: Config, imgs, f_c, y, key):
    cfg = dataclasses.replace(cfg, shuffle_states=False)  # the CNN never sees states
    p = _train_cnn(cfg, imgs, f_c, y, key)
    model = SmallCNN(cfg.cnn_width)
    return lambda im, fc: model.apply(p, im, fc)


# ----------------------------------------------------------------------------- certification

def certify(d: np.ndarray, mae_img: float, mae_state: float, seed_gaps, n_boot: int, rho_min: float, seed: int = 0) -> dict:
    """The rule: L_0.95(paired gap) > 0, rho >= rho_min, and a positive gap in every seed."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(d), (n_boot, len(d)))
    lower = float(np.quantile(d[idx].mean(1), 0.05))
    rho = (mae_img - mae_state) / mae_img
    every = bool(np.all(np.asarray(seed_gaps) > 0))
    return {"bootstrap_lower_bound": lower, "rho": float(rho), "positive_gap_every_seed": every,
            "certified": bool(lower > 0 and rho >= rho_min and every)}


class _Trace:
    """Samples device utilisation (nvidia-smi on GPU, load average on CPU) for the evidence bundle."""

    def __init__(self, period: float = 0.5):
        self.rows, self._stop, self.period = [], threading.Event(), period
        self._t = threading.Thread(target=self._loop, daemon=True)

    def _loop(self):
        import shutil
        import subprocess

        smi = shutil.which("nvidia-smi") if jax.default_backend() == "gpu" else None
        t0 = time.time()
        while not self._stop.is_set():
            row = {"t_s": round(time.time() - t0, 3), "backend": jax.default_backend()}
            if smi:
                out = subprocess.run([smi, "--query-gpu=utilization.gpu,memory.used", "--format=csv,noheader,nounits"],
                                     capture_output=True, text=True).stdout.split("\n")[0].split(",")
                row |= {"gpu_util_pct": float(out[0]), "gpu_mem_mib": float(out[1])}
            else:
                row |= {"load_avg_1m": os.getloadavg()[0], "gpu_util_pct": "n/a (cpu run)"}
            self.rows.append(row)
            self._stop.wait(self.period)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def run_seed(cfg: Config, seed: int) -> dict:
    data = make_dataset(cfg, seed)
    f_c = jnp.asarray(data["f_c"], jnp.float32)
    y = np.asarray(data["y"], np.float32)
    feats = {}
    for ci, cam in enumerate(data["cams"]):
        pre = tuple(a[:, ci] for a in (jnp.stack([v[0] for v in data["pre"]], 1), jnp.stack([v[1] for v in data["pre"]], 1), jnp.stack([v[2] for v in data["pre"]], 1)))
        post = tuple(a[:, ci] for a in (jnp.stack([v[0] for v in data["post"]], 1), jnp.stack([v[1] for v in data["post"]], 1), jnp.stack([v[2] for v in data["post"]], 1)))
        feats[ci] = {"state": np.asarray(state_features(pre, post, cam, f_c)), "image": np.asarray(image_features(pre, post, f_c, cfg.pool)),
                     "cnn": np.asarray(jnp.concatenate([pre[0], post[0]], -1))}
    tr, va, te = data["train"], data["val"], data["test"]
    if cfg.shuffle_states:  # control: states from other episodes of the same split and camera
        rng = np.random.default_rng(seed + 1000)
        for ci in feats:
            s = feats[ci]["state"].copy()
            for split in (tr, va, te):
                s[split] = s[rng.permutation(split)]
            feats[ci]["state"] = s
    y_mu, y_sd = y[tr].mean(), y[tr].std() + 1e-12
    out = {"seed": seed}
    key = jax.random.PRNGKey(seed)
    preds = {}
    for branch in ("image", "state"):
        x = feats[0][branch]
        mu_x, sd_x = x[tr].mean(0), np.maximum(x[tr].std(0), 1e-2)  # n(.) from training only; floor: constant features are not amplified
        norm = lambda a: jnp.asarray((a - mu_x) / sd_x, jnp.float32)
        p = fit_probe(dataclasses.replace(cfg, shuffle_states=False), norm(x[tr]), jnp.asarray((y[tr] - y_mu) / y_sd), key)  # same key: same init
        pred = lambda a: np.asarray(norm(a) @ p["w"] + p["b"]) * y_sd + y_mu
        out[f"{branch}_val_mse"] = float(np.mean((pred(x[va]) - y[va]) ** 2))
        preds[branch] = np.concatenate([pred(feats[ci][branch][te]) for ci in (1, 2)])
    cnn = fit_cnn(cfg, jnp.asarray(feats[0]["cnn"][tr]), f_c[tr], jnp.asarray((y[tr] - y_mu) / y_sd), key)
    preds["cnn"] = np.concatenate([np.asarray(cnn(jnp.asarray(feats[ci]["cnn"][te]), f_c[te])) * y_sd + y_mu for ci in (1, 2)])
    y_te = np.concatenate([y[te], y[te]])
    preds["constant"] = np.full_like(y_te, y_mu)  # the training mean: what a branch without information predicts
    for b in preds:
        out[f"{b}_ood_mae"] = float(np.mean(np.abs(preds[b] - y_te)))
    out["ood_gap"] = out["image_ood_mae"] - out["state_ood_mae"]
    cams = np.repeat(np.array(TEST_CAMERAS), len(te))
    out["_rows"] = [{"seed": seed, "episode": int(e), "camera": c, "target_m": t, **{f"{b}_pred_m": preds[b][i] for b in preds}}
                    for i, (e, c, t) in enumerate(zip(np.concatenate([te, te]), cams, y_te))]
    return out


def run(cfg: Config, out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    t0 = time.time()
    with _Trace() as trace:
        per_seed = [run_seed(cfg, s) for s in cfg.seeds]
    rows = [r for s in per_seed for r in s.pop("_rows")]
    err = {b: np.array([abs(r[f"{b}_pred_m"] - r["target_m"]) for r in rows]) for b in ("image", "state", "cnn", "constant")}

    def state_beats(branch: str) -> dict:  # the certification rule, the state branch against `branch`
        return certify(err[branch] - err["state"], float(err[branch].mean()), float(err["state"].mean()),
                       [s[f"{branch}_ood_mae"] - s["state_ood_mae"] for s in per_seed], cfg.bootstrap, cfg.rho_min)

    # the headline: the image probe; beside it the CNN, and the training mean (does the state branch
    # carry information out of view at all?)
    cert, cert_cnn, cert_const = (state_beats(b) for b in ("image", "cnn", "constant"))
    metrics = {"avg_image_val_mse": float(np.mean([s["image_val_mse"] for s in per_seed])),
               "avg_state_val_mse": float(np.mean([s["state_val_mse"] for s in per_seed])),
               "ood_image_mae": float(err["image"].mean()), "ood_state_mae": float(err["state"].mean()), "ood_cnn_mae": float(err["cnn"].mean()),
               "ood_mae_reduction": cert["rho"], **cert, "verdict": "certified" if cert["certified"] else "not certified",
               "ood_constant_mae": float(err["constant"].mean()), "cnn_vs_state": cert_cnn, "constant_vs_state": cert_const,
               "seed_reported_reduction": 0.463, "shuffled_states": cfg.shuffle_states,
               "n_ood_pairs": len(rows), "backend": jax.default_backend(), "wall_clock_s": time.time() - t0}
    write_json(out_dir / "metrics.json", metrics)
    write_csv(out_dir / "seed_metrics.csv", per_seed)
    write_csv(out_dir / "ood_predictions.csv", rows)
    write_csv(out_dir / "utilisation_trace.csv", trace.rows or [{"t_s": 0.0, "backend": jax.default_backend()}])
    fig, ax = subplots(1, 2, figsize=(10, 4))
    y_t = np.array([r["target_m"] for r in rows])
    for k, c in (("image", "tab:blue"), ("cnn", "tab:purple"), ("state", "tab:green")):
        ax[0].scatter(y_t, [r[f"{k}_pred_m"] for r in rows], s=4, color=c, label=k, alpha=0.6)
    ax[0].plot([y_t.min(), y_t.max()], [y_t.min(), y_t.max()], "k--", lw=1)
    ax[0].set(xlabel="target displacement (m)", ylabel="prediction (m)", title="held-out cameras")
    ax[0].legend()
    x = np.arange(len(per_seed))
    for off, k, c in ((-0.27, "image", "tab:blue"), (0.0, "cnn", "tab:purple"), (0.27, "state", "tab:green")):
        ax[1].bar(x + off, [s[f"{k}_ood_mae"] for s in per_seed], width=0.27, color=c, label=k)
    ax[1].set_xticks(x, [f"seed {s['seed']}" for s in per_seed])
    ax[1].set(ylabel="OOD MAE (m)", title=f"verdict: {metrics['verdict']}")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out_dir / "benchmark.png", dpi=110)
    return metrics

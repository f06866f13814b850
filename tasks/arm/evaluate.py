"""How good is an ACT arm policy: the seed's measurements, in simulation, and its plots.

* replay error on training episodes: the chunk's first action vs the recorded one (joint
  error in degrees over the 4 arm joints, gripper open/closed accuracy); seed: 0.68 deg, 99.6 %;
* closed-loop success by zone (center / left / right) over many randomised trials, for each
  gripper rule (`latest` = the seed's fix, `ensemble` = the seed's mistake), at a control rate
  that may differ from the 6 Hz of the demos (the seed ran at 5 Hz); also the gripper lag;
* plots: loss curves (L1, KL on a log scale), success by zone, decoder cross-attention maps.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.bc import ensembling
from mjxlab.bc.act import ACT, Normalizer, predict_chunk
from mjxlab.run.plots import subplots

from .arm import GRIPPER_CLOSED_DEG, GRIPPER_INDEX, GRIPPER_OPEN_DEG, HOME_DEG
from .demos import make_env
from .env import ZONES, ArmEnvConfig, sample_in_zone

GRIPPER_MID_DEG = 0.5 * (GRIPPER_CLOSED_DEG + GRIPPER_OPEN_DEG)


def gripper_ensemble_config(k: float = 0.01, mode: str = "latest", band: float = 0.25) -> ensembling.EnsembleConfig:
    """Ensembling with the hysteresis band placed between the closed and open servo angles."""
    span = GRIPPER_OPEN_DEG - GRIPPER_CLOSED_DEG
    return ensembling.EnsembleConfig(k=k, gripper_mode=mode, gripper_index=GRIPPER_INDEX,
                                     low_threshold=GRIPPER_CLOSED_DEG + band * span, high_threshold=GRIPPER_OPEN_DEG - band * span,
                                     low_value=GRIPPER_CLOSED_DEG, high_value=GRIPPER_OPEN_DEG)


# ----------------------------------------------------------------------------- replay


@functools.lru_cache(maxsize=None)
def _predict_fn(model: ACT):
    return jax.jit(lambda v, n, img, st: predict_chunk(model, v, n, img.astype(jnp.float32) / 255.0, st))


def replay_error(model: ACT, variables: dict, norm: Normalizer, data: dict, batch: int = 64) -> dict:
    """Predict at every recorded frame and compare the chunk's first action with the recorded
    action: the seed's replay check of a policy against its own training episodes."""
    fn = _predict_fn(model)
    e_idx, t_idx = np.nonzero(np.arange(data["state"].shape[1])[None] < data["length"][:, None])
    preds = []
    for lo in range(0, len(e_idx), batch):
        sl = slice(lo, lo + batch)
        e, t = e_idx[sl], t_idx[sl]
        n = len(e)
        pad = lambda x: np.concatenate([x, np.repeat(x[-1:], batch - n, 0)]) if n < batch else x  # noqa: E731
        out = fn(variables, norm, jnp.asarray(pad(data["image"][e, t])), jnp.asarray(pad(data["state"][e, t])))
        preds.append(np.asarray(out[:n, 0]))
    pred = np.concatenate(preds)
    true = data["action"][e_idx, t_idx]
    joint_err = np.abs(pred[:, :4] - true[:, :4])
    grip_ok = (pred[:, GRIPPER_INDEX] < GRIPPER_MID_DEG) == (true[:, GRIPPER_INDEX] < GRIPPER_MID_DEG)
    return {"replay_joint_error_deg": float(joint_err.mean()), "replay_joint_error_deg_per_joint": joint_err.mean(0).tolist(),
            "replay_gripper_accuracy": float(grip_ok.mean()), "replay_frames": int(len(pred))}


# ----------------------------------------------------------------------------- closed loop


@functools.lru_cache(maxsize=None)
def _closed_loop_fn(env_cfg: ArmEnvConfig, model: ACT, ens_cfg: ensembling.EnsembleConfig):
    env = make_env(env_cfg)
    home = jnp.asarray(HOME_DEG, jnp.float32)
    c = model.cfg

    def one(variables, norm, rng, placement, mode):
        s0 = env.raw_initial(rng, placement)

        def body(carry, k):
            s, ens = carry
            obs = env.observe(s)
            chunk = predict_chunk(model, variables, norm, obs["image"][None].astype(jnp.float32) / 255.0, obs["state"][None])[0]
            ens2, act = ensembling.update(ens_cfg, ens, chunk, mode)
            first = k == 0  # iteration 0 settles the arm at home; the policy starts at frame 0
            cmd = jnp.where(first, home, act)
            ens = jax.tree.map(lambda a, b: jnp.where(first, a, b), ens, ens2)
            return (env.advance(s, cmd), ens), {"raw_grip": chunk[0, GRIPPER_INDEX], "cmd_grip": cmd[GRIPPER_INDEX]}

        (s, _), trace = jax.lax.scan(body, (s0, ensembling.init(c.chunk_size, c.state_dim)), jnp.arange(env_cfg.num_steps + 1))
        return {"success": s.metrics["success"], "max_lifted_s": s.info["max_lifted_s"], "zone": s.info["zone"],
                **jax.tree.map(lambda x: x[1:], trace)}

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0)))


def _first_below(x: np.ndarray, thr: float) -> np.ndarray:
    below = x < thr
    return np.where(below.any(1), below.argmax(1), -1)


def closed_loop(env_cfg: ArmEnvConfig, model: ACT, variables: dict, norm: Normalizer, trials_per_zone: int,
                gripper_modes: tuple[str, ...] = ("latest", "ensemble"), control_hz: float | None = None,
                k: float = 0.01, seed: int = 0, batch: int = 64) -> dict:
    """Success rate per zone and gripper rule over `trials_per_zone` randomised trials each, run
    at `control_hz` (the demos' rate when None). Every (rule, zone) cell sees the same
    placements and randomisation, so cells differ only in what they name."""
    if control_hz is not None:
        env_cfg = dataclasses.replace(env_cfg, control_hz=float(control_hz))
    fn = _closed_loop_fn(env_cfg, model, gripper_ensemble_config(k))
    modes = [ensembling.GRIPPER_MODES.index(m) for m in gripper_modes]
    keys = jax.random.split(jax.random.PRNGKey(seed), len(ZONES) * trials_per_zone)
    zone = np.repeat(np.arange(len(ZONES)), trials_per_zone)
    place = jax.vmap(lambda kk, z: sample_in_zone(kk, env_cfg.workspace, z))(keys, jnp.asarray(zone))
    n = len(modes) * len(zone)
    all_keys = jnp.tile(keys, (len(modes), 1))
    all_place = jnp.tile(place, (len(modes), 1))
    all_mode = np.repeat(modes, len(zone))
    parts = []
    for lo in range(0, n, batch):
        hi = min(lo + batch, n)
        idx = np.concatenate([np.arange(lo, hi), np.full(batch - (hi - lo), hi - 1)]) if n > batch else np.arange(lo, hi)
        out = fn(variables, norm, all_keys[idx], all_place[idx], jnp.asarray(all_mode[idx], jnp.int32))
        parts.append(jax.tree.map(lambda x: np.asarray(x)[: hi - lo], out))
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    result: dict = {"control_hz": env_cfg.control_hz, "trials_per_zone": trials_per_zone, "by_rule": {}}
    for i, name in enumerate(gripper_modes):
        sl = slice(i * len(zone), (i + 1) * len(zone))
        succ = out["success"][sl]
        raw_t, cmd_t = _first_below(out["raw_grip"][sl], GRIPPER_MID_DEG), _first_below(out["cmd_grip"][sl], GRIPPER_MID_DEG)
        ok = (raw_t >= 0) & (cmd_t >= 0)
        lag = (cmd_t - raw_t)[ok] / env_cfg.control_hz
        result["by_rule"][name] = {
            "success": float(succ.mean()),
            "by_zone": {z: float(succ[zone == j].mean()) for j, z in enumerate(ZONES)},
            "gripper_lag_s": float(lag.mean()) if ok.any() else None,
            "closed_trials": int(ok.sum()),
        }
    return result


# ----------------------------------------------------------------------------- plots


def plot_losses(rows: list[dict], path: Path) -> None:
    steps = [r["optimizer_steps"] for r in rows if "l1" in r]
    fig, (a, b) = subplots(1, 2, figsize=(10, 3.5))
    a.plot(steps, [r["l1"] for r in rows if "l1" in r])
    a.set(xlabel="training step", ylabel="L1 (normalised)", title="reconstruction")
    b.semilogy(steps, [max(r["kl"], 1e-12) for r in rows if "l1" in r])
    b.set(xlabel="training step", ylabel="KL", title="KL (log scale)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def plot_success_by_zone(result: dict, path: Path) -> None:
    rules = list(result["by_rule"])
    fig, ax = subplots(figsize=(6, 3.5))
    width = 0.8 / max(len(rules), 1)
    for i, r in enumerate(rules):
        vals = [100 * result["by_rule"][r]["by_zone"][z] for z in ZONES]
        ax.bar(np.arange(len(ZONES)) + i * width, vals, width, label=f"gripper: {r}")
    ax.set_xticks(np.arange(len(ZONES)) + width * (len(rules) - 1) / 2, ZONES)
    ax.set(ylabel="success %", ylim=(0, 100), title=f"closed-loop success at {result['control_hz']:g} Hz")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def attention_maps(model: ACT, variables: dict, norm: Normalizer, image: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Head-averaged cross-attention of the last decoder layer for one frame: the visual part as
    a grid [chunk, h, w] and the share each query gives the state and z tokens [chunk, 2]."""
    from mjxlab.bc.act import token_grid

    fn = jax.jit(lambda v, n, i, s: predict_chunk(model, v, n, i, s, with_attention=True))
    _, attn = fn(variables, norm, jnp.asarray(image[None], jnp.float32) / 255.0, jnp.asarray(state[None]))
    w = np.asarray(attn[-1][0]).mean(0)  # [chunk, tokens]
    h, ww = token_grid(model.cfg)
    return w[:, : h * ww].reshape(-1, h, ww), w[:, h * ww:]


def plot_attention(model: ACT, variables: dict, norm: Normalizer, episode: dict, path: Path,
                   frames: tuple[int, ...] | None = None, queries: tuple[int, ...] | None = None) -> dict:
    """The seed's figure: for a few frames of one episode, where queries 0, mid and last look."""
    T = int(episode["length"])
    c = model.cfg.chunk_size
    frames = frames or (0, T // 3, 2 * T // 3)
    queries = queries or (0, c // 2, c - 1)
    fig, axes = subplots(len(queries), len(frames), figsize=(3.2 * len(frames), 2.6 * len(queries)), squeeze=False)
    z_share = []
    for j, f in enumerate(frames):
        grid, extra = attention_maps(model, variables, norm, episode["image"][f], episode["state"][f])
        z_share.append(float(extra[:, 1].mean()))
        img = episode["image"][f]
        for i, q in enumerate(queries):
            ax = axes[i, j]
            ax.imshow(img)
            ax.imshow(grid[q], cmap="inferno", alpha=0.55, extent=(0, img.shape[1], img.shape[0], 0), interpolation="bilinear")
            ax.set_axis_off()
            ax.set_title(f"frame {f}, query {q}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return {"z_attention_share": float(np.mean(z_share))}

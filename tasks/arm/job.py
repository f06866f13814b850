"""`mjxlab train configs/act_arm.yaml`: scripted demos in the MJX arm -> ACT -> evaluation.

train: generate (or load) demonstrations, fit the normaliser, then train on the host loop
(`mjxlab.run.loop.run_loop`): jitted chunks of `log_every` optimiser steps (lax.scan), a metrics
row of L1/KL per chunk in optimiser steps, orbax checkpoints of the whole learner so a run
resumes where it stopped. evaluate: replay error, closed-loop success by zone and gripper rule
at the configured control rate, and the plots.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mjxlab import jobs
from mjxlab.bc.act import ACT, ACTConfig, Normalizer, init_variables, load_torchvision_resnet18, loss_fn, param_count
from mjxlab.config import ConfigError
from mjxlab.run import loop as loop_lib
from mjxlab.run.checkpoint import restore_checkpoint
from mjxlab.run.rundir import RunDir

from . import demos as demos_lib
from . import evaluate as eval_lib
from .env import ArmEnvConfig


@dataclass(frozen=True)
class DemoConfig:
    num_episodes: int = 50  # the seed had 50 teleoperated demos
    distribution: str = "center"  # center (the seed's bias) | uniform
    batch: int = 50  # episodes simulated in parallel
    seed: int = 0
    sag_compensation: float = 1.0
    write_episodes: bool = True  # save them under <run>/episodes in the teleop format
    episodes_dir: str = ""  # train on recorded episodes (e.g. real teleop) instead of generating
    only_successful: bool = True


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 100_000
    batch_size: int = 8
    lr: float = 1e-5  # ACT / LeRobot defaults
    backbone_lr: float = 1e-5
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    log_every: int = 100  # optimiser steps per jitted chunk (one metrics row each)
    checkpoint_every: int = 5000  # optimiser steps (rounded to whole chunks)
    seed: int = 0
    pretrained_backbone: str = ""  # a local torchvision resnet18 state dict as .npz
    time_limit_s: float = 0.0  # stop (checkpoint, plots as at the end) after the chunk that passes it; 0: none
    progress_bar: bool = True


@dataclass(frozen=True)
class EvalConfig:
    trials_per_zone: int = 100
    control_hz: float = 5.0  # the seed trained at 6 Hz and ran at 5 Hz
    gripper_modes: tuple[str, ...] = ("latest", "ensemble")
    ensemble_k: float = 0.01
    replay_episodes: int = 50
    batch: int = 64
    seed: int = 1


EvalRequest = jobs.overrides_request(
    "EvalRequest", EvalConfig, module=__name__,
    doc="`mjxlab eval RUN` of an act_arm run: replay error and closed-loop success by zone; an option left out keeps the run's eval.*")


@dataclass(frozen=True)
class Config:
    task: str = "act_arm"
    env: ArmEnvConfig = field(default_factory=ArmEnvConfig)
    model: ACTConfig = field(default_factory=ACTConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


@struct.dataclass
class Learner:
    params: dict
    batch_stats: dict
    opt_state: optax.OptState
    step: jax.Array
    rng: jax.Array


def check(cfg: Config) -> None:
    cam, m = cfg.env.camera, cfg.model
    if (cam.height, cam.width) != (m.image_height, m.image_width):
        raise ConfigError(f"model.image_height/width ({m.image_height}x{m.image_width}) must equal env.camera.height/width "
                          f"({cam.height}x{cam.width}): the policy sees the camera image as rendered")
    if m.d_model % m.n_heads or m.d_model % 4:
        raise ConfigError(f"model.d_model ({m.d_model}) must be divisible by model.n_heads ({m.n_heads}) and by 4")
    if cfg.demos.distribution not in ("center", "uniform"):
        raise ConfigError(f"demos.distribution must be 'center' or 'uniform', got {cfg.demos.distribution!r}")


# ----------------------------------------------------------------------------- data


def load_demos(cfg: Config, run: RunDir | None = None) -> dict:
    """The training episodes: recorded ones from `demos.episodes_dir`, else scripted ones."""
    d = cfg.demos
    if d.episodes_dir:
        return demos_lib.read_episodes(d.episodes_dir, cfg.model.image_height, cfg.model.image_width, d.num_episodes)
    env_cfg = dataclasses.replace(cfg.env, workspace=dataclasses.replace(cfg.env.workspace, distribution=d.distribution))
    out = demos_lib.generate(env_cfg, d.num_episodes, seed=d.seed, batch=min(d.batch, d.num_episodes),
                             expert=demos_lib.ExpertConfig(sag_compensation=d.sag_compensation))
    scripted_success = float(out["success"].mean())
    if d.only_successful and out["success"].any():
        keep = out["success"] > 0
        out = {k: v[keep] for k, v in out.items()}
    out["scripted_success"] = np.float64(scripted_success)
    if run is not None and d.write_episodes:
        demos_lib.write_episodes(run.path / "episodes", out, cfg.env.control_hz)
    return out


def sample_batch(data: dict, rng: jax.Array, batch_size: int, chunk: int) -> dict:
    """Random (episode, frame) pairs with the next `chunk` actions, padded past the episode end
    with its last action and flagged in `pad_mask` (True = padded)."""
    k_e, k_t = jax.random.split(rng)
    n = data["length"].shape[0]
    e = jax.random.randint(k_e, (batch_size,), 0, n)
    length = data["length"][e]
    t = jnp.floor(jax.random.uniform(k_t, (batch_size,)) * length).astype(jnp.int32)
    idx = t[:, None] + jnp.arange(chunk)[None]
    pad = idx >= length[:, None]
    idx = jnp.minimum(idx, length[:, None] - 1)
    return {"image": data["image"][e, t], "state": data["state"][e, t],
            "actions": data["action"][e[:, None], idx], "pad_mask": pad}


def make_optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    label = lambda params: {k: ("backbone" if k == "backbone" else "rest") for k in params}  # noqa: E731
    return optax.chain(
        optax.clip_by_global_norm(tc.grad_clip),
        optax.multi_transform({"backbone": optax.adamw(tc.backbone_lr, weight_decay=tc.weight_decay),
                               "rest": optax.adamw(tc.lr, weight_decay=tc.weight_decay)}, label),
    )


def make_train_chunk(model: ACT, tx: optax.GradientTransformation, batch_size: int, steps: int):
    """A jitted function running `steps` optimiser updates (lax.scan) -> (learner, mean metrics)."""

    def update(learner: Learner, data: dict, norm: Normalizer):
        rng, k_batch, k_loss = jax.random.split(learner.rng, 3)
        batch = sample_batch(data, k_batch, batch_size, model.cfg.chunk_size)
        grads, metrics = jax.grad(loss_fn, argnums=1, has_aux=True)(model, learner.params, learner.batch_stats, norm, batch, k_loss)
        updates, opt_state = tx.update(grads, learner.opt_state, learner.params)
        params = optax.apply_updates(learner.params, updates)
        return learner.replace(params=params, opt_state=opt_state, step=learner.step + 1, rng=rng), metrics

    @jax.jit
    def chunk(learner: Learner, data: dict, norm: Normalizer):
        learner, metrics = jax.lax.scan(lambda l, _: update(l, data, norm), learner, None, length=steps)
        return learner, jax.tree.map(jnp.mean, metrics)

    return chunk


def init_learner(cfg: Config, model: ACT, tx: optax.GradientTransformation) -> Learner:
    rng = jax.random.PRNGKey(cfg.train.seed)
    k_init, k_train = jax.random.split(rng)
    variables = init_variables(model, k_init)
    if cfg.train.pretrained_backbone:
        variables = load_torchvision_resnet18(cfg.train.pretrained_backbone, variables)
    params, stats = variables["params"], variables["batch_stats"]
    return Learner(params, stats, tx.init(params), jnp.zeros((), jnp.int32), k_train)


def _norm_tree(norm: Normalizer) -> dict:
    return {k: np.asarray(getattr(norm, k)) for k in ("state_mean", "state_std", "action_mean", "action_std")}


# ----------------------------------------------------------------------------- train / evaluate


def train(cfg: Config, run: RunDir, resume: bool = False) -> dict:
    check(cfg)
    t0 = time.time()
    data_np = load_demos(cfg, run)
    n_eps = int(data_np["length"].shape[0])
    demo_info = {"episodes": n_eps, "frames": int(data_np["length"].sum()), "demo_seconds": time.time() - t0}
    if "scripted_success" in data_np:
        demo_info["scripted_success"] = float(data_np.pop("scripted_success"))
    norm = Normalizer.fit_episodes(data_np)
    data = {k: jnp.asarray(data_np[k]) for k in ("image", "state", "action", "length")}
    (run.path / "normalizer.json").write_text(json.dumps({k: v.tolist() for k, v in _norm_tree(norm).items()}))

    model = ACT(cfg.model)
    tx = make_optimizer(cfg.train)
    trainable, n_params = make_trainable(cfg, model, tx, data, norm)
    print(f"ACT: {n_params / 1e6:.2f}M parameters (seed: 18.7M); {n_eps} episodes, {demo_info['frames']} frames")
    learner, summary = loop_lib.run_loop(trainable, loop_config(cfg), run, resume=resume, meta={"params": n_params})
    eval_lib.plot_losses(run.read_metrics(), run.plots / "losses.png")
    return {**summary, "step": int(learner.step), "params": n_params, **demo_info}


def loop_config(cfg: Config) -> loop_lib.LoopConfig:
    """The host loop's settings: no periodic evaluation (closed-loop trials are `mjxlab eval`'s)."""
    t = cfg.train
    return loop_lib.LoopConfig(eval_every_chunks=0, checkpoint_every_chunks=max(1, t.checkpoint_every // chunk_steps(cfg)),
                               progress_bar=t.progress_bar, time_limit_s=t.time_limit_s)


def chunk_steps(cfg: Config) -> int:
    return max(1, min(cfg.train.log_every, cfg.train.steps))


def make_trainable(cfg: Config, model: ACT, tx: optax.GradientTransformation, data: dict, norm: Normalizer) -> tuple[loop_lib.Trainable, int]:
    """(what the host loop trains, parameter count): chunks of optimiser steps on `data`."""
    run_chunk = make_train_chunk(model, tx, cfg.train.batch_size, chunk_steps(cfg))
    learner = init_learner(cfg, model, tx)
    trainable = loop_lib.Trainable(
        init=lambda: learner,
        chunk=lambda state: run_chunk(state, data, norm),
        steps=lambda state: int(state.step),
        total_steps=cfg.train.steps,
        chunk_steps=chunk_steps(cfg),
        step_unit="optimizer_steps",
        checkpoint_tree=lambda state: state,
        restore=lambda state, tree: jax.tree.map(jnp.asarray, tree),
        advice="Lower train.lr / train.backbone_lr or train.grad_clip.",
    )
    return trainable, param_count(learner.params)


def load_policy(run: RunDir, checkpoint: str | int | None = "last") -> tuple[Config, ACT, dict, Normalizer]:
    """The trained model of a run at a checkpoint (last | STEP): (config, module, variables, normaliser)."""
    cfg = run.load_config()
    model = ACT(cfg.model)
    learner, _ = restore_checkpoint(run.checkpoints, learner_template(cfg, model), checkpoint)
    return cfg, model, {"params": learner.params, "batch_stats": learner.batch_stats}, load_normalizer(run)


def learner_template(cfg: Config, model: ACT) -> Learner:
    """The learner's shapes: the restore overwrites every value, so tracing the init is enough (no compile)."""
    no_download = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, pretrained_backbone=""))
    return jax.eval_shape(lambda: init_learner(no_download, model, make_optimizer(cfg.train)))


def load_normalizer(run: RunDir) -> Normalizer:
    n = json.loads((run.path / "normalizer.json").read_text())
    return Normalizer(**{k: jnp.asarray(v, jnp.float32) for k, v in n.items()})


def evaluate(run: RunDir, request: EvalRequest = EvalRequest(), state: Learner | None = None) -> dict:
    """Replay error, closed-loop success by zone x gripper rule, plots; written to <run>/eval.
    `state`: a learner in memory instead of the request's checkpoint."""
    if state is None:
        cfg, model, variables, norm = load_policy(run, request.checkpoint)
    else:
        cfg = run.load_config()
        model, variables, norm = ACT(cfg.model), {"params": state.params, "batch_stats": state.batch_stats}, load_normalizer(run)
    ec = jobs.apply_overrides(cfg.eval, request)
    if (run.path / "episodes").exists():
        data = demos_lib.read_episodes(run.path / "episodes", cfg.model.image_height, cfg.model.image_width, ec.replay_episodes)
    else:
        data = load_demos(cfg)
        data.pop("scripted_success", None)
        data = {k: v[: ec.replay_episodes] for k, v in data.items()}
    result = {"replay": eval_lib.replay_error(model, variables, norm, data, batch=ec.batch)}
    result["closed_loop"] = eval_lib.closed_loop(cfg.env, model, variables, norm, ec.trials_per_zone, ec.gripper_modes,
                                                 ec.control_hz, ec.ensemble_k, ec.seed, ec.batch)
    eval_lib.plot_success_by_zone(result["closed_loop"], run.eval / "success_by_zone.png")
    first = {k: v[0] for k, v in data.items()}
    result["attention"] = eval_lib.plot_attention(model, variables, norm, first, run.eval / "cross_attention.png")
    if run.metrics_file.exists():
        eval_lib.plot_losses(run.read_metrics(), run.eval / "losses.png")
    (run.eval / "eval.json").write_text(json.dumps(result, indent=2))
    return result

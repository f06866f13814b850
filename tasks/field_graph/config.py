"""The field-graph job's config: schedules, phases, model sizes, held-out evaluation; its checks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax

from mjxlab.config import ConfigError

from . import cross_encoder as cross_lib
from . import data as data_lib
from . import demos as demos_lib
from . import encoder as enc_lib
from . import field as field_lib
from . import vectorizer as vec_lib

SCHEDULES = ("staged", "end_to_end", "both")
STAGED_PHASES = ("phase1", "phase2", "phase3a", "phase3b")
E2E_PHASES = ("e2e_warmup", "e2e_joint", "e2e_refine")
MODEL_KEYS = ("encoder", "field", "vectorizer", "cross")
STEP_UNIT = "optimizer_steps"  # metrics rows and checkpoints count optimiser steps over all phases
PHASE_METRICS = {
    "phase1": ("pos_err_cm", "contact_f1", "exist_acc", "sdf_mae_mm"),
    "phase2": ("retrieval_acc", "hard_negative_acc", "probe_r2_mass", "probe_r2_friction"),
    "phase3a": ("text_retrieval_acc",),
    "phase3b": ("task_success", "bc_mse", "expert_success"),
}




@dataclass(frozen=True)
class PhaseConfig:
    steps: int = 1000
    lr: float = 3e-4
    # constant (the seed's) | cosine: from lr (after warmup_steps of linear ramp) down to
    # lr * final_lr_fraction at the phase's last step, the decay starting at decay_from (a fraction
    # of the phase; docs/field_graph/pipeline.md)
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    final_lr_fraction: float = 0.05
    decay_from: float = 0.0
    log_every: int = 100  # optimiser steps per chunk of the host loop (one metrics row each)
    eval_every: int = 0  # steps between held-out evaluations (rounded to whole chunks); 0 = only at the end of the phase
    checkpoint_every: int = 1000  # steps (rounded to whole chunks)


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 32  # scenes per step (all phases: the scene sampler compiles once)
    # 0: fresh scenes each step; N (a multiple of batch_size): N scenes labelled in one batch, each
    # served once (a labelled batch costs the settle's MJX steps almost whatever its size)
    scene_pool: int = 0
    seed: int = 0
    # PRNG implementation of every key in the job. Why rbg: XLA:CPU spends ~7 s compiling one
    # rank-4 threefry draw (a conv kernel init) and seconds per vmapped draw; rbg draws compile in
    # ~1 s, which is most of the difference between a 2-minute and a 6-minute CPU preset.
    prng_impl: str = "rbg"  # rbg | threefry2x32 | unsafe_rbg
    grad_clip: float = 1.0
    weight_decay: float = 1e-4
    time_limit_s: float = 0.0  # over all phases: stop (checkpoint, plots) after the chunk that passes it; 0: none
    progress_bar: bool = True
    phase1: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=50_000))
    phase2: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=100_000))
    phase3a: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=50_000))
    phase3b: PhaseConfig = dataclasses.field(default_factory=lambda: PhaseConfig(steps=100_000))


@dataclass(frozen=True)
class EndToEndConfig:
    """Seed Section 10. Steps: the staged total, split into warm-up / joint / refinement."""
    warmup_fraction: float = 0.1
    refine_fraction: float = 0.2
    warmup_lr: float = 3e-5
    lr: float = 3e-4
    refine_lr: float = 1e-4
    lr_schedule: str = "constant"  # constant | cosine: the joint segment's lr decays to lr * final_lr_fraction
    final_lr_fraction: float = 0.05
    supervised_weight: float = 1.0
    contrastive_weight: float = 1.0
    align_weight: float = 1.0
    action_weight: float = 1.0
    log_every: int = 100
    eval_every: int = 0
    checkpoint_every: int = 1000


@dataclass(frozen=True)
class EvalConfig:
    scenes: int = 512  # held-out scenes (rounded up to whole batches)
    seed: int = 1_000_003  # its own PRNG stream: never a training scene
    # targets: the seed's (pose < 1 cm, contact F1 > 0.9, probe R^2 > 0.8); the retrieval and
    # task-success thresholds are ours (the seed names the metrics without a number)
    pos_err_cm: float = 1.0
    contact_f1: float = 0.9
    probe_r2: float = 0.8
    retrieval_acc: float = 0.9
    text_retrieval_acc: float = 0.9
    task_success: float = 0.8
    # the query API from predicted beliefs vs ground truth (query_eval.py), in `mjxlab eval`
    query_scenes: int = 64  # 0 = skip
    query_what_if: bool = True  # steps MJX twice per object: the slow part on a CPU


@dataclass(frozen=True)
class Config:
    task: str = "field_graph"
    schedule: str = "staged"  # staged | end_to_end | both
    scenes: data_lib.SceneDataConfig = dataclasses.field(default_factory=data_lib.SceneDataConfig)
    encoder: enc_lib.EncoderConfig = dataclasses.field(default_factory=enc_lib.EncoderConfig)
    encoder_loss: enc_lib.EncoderLossConfig = dataclasses.field(default_factory=enc_lib.EncoderLossConfig)
    field: field_lib.FieldConfig = dataclasses.field(default_factory=field_lib.FieldConfig)
    vectorizer: vec_lib.VectorizerConfig = dataclasses.field(default_factory=vec_lib.VectorizerConfig)
    cross: cross_lib.CrossEncoderConfig = dataclasses.field(default_factory=cross_lib.CrossEncoderConfig)
    reach: demos_lib.ReachConfig = dataclasses.field(default_factory=demos_lib.ReachConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    end_to_end: EndToEndConfig = dataclasses.field(default_factory=EndToEndConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)


PRNG_IMPLS = ("rbg", "threefry2x32", "unsafe_rbg")
LR_SCHEDULES = ("constant", "cosine")


def make_key(cfg: Config, seed: int) -> jax.Array:
    return jax.random.key(seed, impl=cfg.train.prng_impl)


def check(cfg: Config) -> None:
    if cfg.train.prng_impl not in PRNG_IMPLS:
        raise ConfigError(f"train.prng_impl={cfg.train.prng_impl!r}; use one of {', '.join(PRNG_IMPLS)}")
    if cfg.schedule not in SCHEDULES:
        raise ConfigError(f"schedule={cfg.schedule!r}; use one of {', '.join(SCHEDULES)}")
    if cfg.encoder.image_size != cfg.scenes.image_size:
        raise ConfigError(f"encoder.image_size ({cfg.encoder.image_size}) must equal scenes.image_size "
                          f"({cfg.scenes.image_size}): the encoder sees the images as rendered")
    if cfg.field.latent_dim not in (None, cfg.encoder.latent_dim):
        raise ConfigError(f"field.latent_dim={cfg.field.latent_dim} but encoder.latent_dim={cfg.encoder.latent_dim}: the "
                          "field reads the encoder's slot latents; drop field.latent_dim (it follows the encoder)")
    data_lib.check(cfg.scenes)
    enc_lib.check(cfg.encoder, cfg.scenes.max_objects)
    vec_lib.check(cfg.vectorizer)
    if cfg.train.batch_size < 2:
        raise ConfigError(f"train.batch_size={cfg.train.batch_size}: contrastive phases need >= 2 scenes per batch")
    if cfg.eval.scenes < 4:
        raise ConfigError(f"eval.scenes={cfg.eval.scenes}: the physics probe needs >= 4 held-out scenes")
    for name in STAGED_PHASES:
        pc: PhaseConfig = getattr(cfg.train, name)
        if pc.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"train.{name}.lr_schedule={pc.lr_schedule!r}; use one of {', '.join(LR_SCHEDULES)}")
        if not 0 <= pc.warmup_steps < max(pc.steps, 1):
            raise ConfigError(f"train.{name}.warmup_steps={pc.warmup_steps} must be >= 0 and below the phase's steps ({pc.steps})")
        if not 0 <= pc.decay_from < 1:
            raise ConfigError(f"train.{name}.decay_from={pc.decay_from} must lie in [0, 1) (the decay starts after the warm-up in any case)")
        if not 0 <= pc.final_lr_fraction <= 1:
            raise ConfigError(f"train.{name}.final_lr_fraction={pc.final_lr_fraction} must lie in [0, 1]")
    e = cfg.end_to_end
    if e.lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"end_to_end.lr_schedule={e.lr_schedule!r}; use one of {', '.join(LR_SCHEDULES)}")
    if not 0 <= e.final_lr_fraction <= 1:
        raise ConfigError(f"end_to_end.final_lr_fraction={e.final_lr_fraction} must lie in [0, 1]")
    if not (0 <= e.warmup_fraction and 0 <= e.refine_fraction and e.warmup_fraction + e.refine_fraction < 1):
        raise ConfigError("end_to_end.warmup_fraction and refine_fraction must be >= 0 with a sum < 1 "
                          f"(got {e.warmup_fraction} + {e.refine_fraction}): the joint phase needs steps")


def schedules(cfg: Config) -> tuple[str, ...]:
    return {"staged": ("staged",), "end_to_end": ("end_to_end",), "both": ("staged", "end_to_end")}[cfg.schedule]


def e2e_steps(cfg: Config) -> tuple[int, int, int]:
    """(warm-up, joint, refinement) steps: the staged total split by the configured fractions."""
    t = cfg.train
    total = t.phase1.steps + t.phase2.steps + t.phase3a.steps + t.phase3b.steps
    warm = int(round(total * cfg.end_to_end.warmup_fraction))
    refine = int(round(total * cfg.end_to_end.refine_fraction))
    return warm, total - warm - refine, refine

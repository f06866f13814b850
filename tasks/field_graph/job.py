"""`mjxlab train configs/field_graph.yaml`: the three-model pipeline, staged or end to end.

Schedules (config `schedule`):

* `staged` (seed Section 7): phase1 (encoder + belief field, supervised) -> phase2 (vectorizer,
  InfoNCE, encoder frozen) -> phase3a (cross-encoder alignment, CLIP InfoNCE) -> phase3b (action
  head, behaviour cloning, alignment frozen). Each phase starts a fresh optimiser on the previous
  phase's parameters; frozen parts get `optax.set_to_zero` through `optax.multi_transform` and a
  stop-gradient (no backward pass through them).
* `end_to_end` (seed Section 10): e2e_warmup (L_sup + L_ctr, small lr) -> e2e_joint (L_sup +
  L_ctr + L_align + L_action, every model) -> e2e_refine (L_action, encoder and field frozen).
  One optimiser runs through the three; the phase decides (from the step) the loss weights, the
  learning rate and which models' updates are applied, so they share one compiled update. The
  action loss back-propagates through the cross-encoder, the vectorizer and the encoder.
  Its total number of optimiser steps (and scenes) equals the staged schedule's.
* `both`: staged, then end_to_end from the same initial parameters, in one run directory.

Every step draws fresh scenes (data.make_sampler: one jitted, vmapped labeller), or
`train.scene_pool` of them labelled at once and served a batch at a time (data.make_step_sampler). Each phase is
one call of the host loop (`mjxlab.run.loop.run_loop`): chunks of `log_every` optimiser steps,
rows `<phase>/<metric>` counted in optimiser steps over all phases, held-out evaluations
(`<phase>/eval/<metric>`) every `eval_every` steps and at the end of the phase, checkpoints in
`checkpoints/<phase>/`, resume mid-phase, NaN guard, time limit (`train.time_limit_s`, over all
phases). `phases.json` records finished phases; `--resume` skips them (restoring their final
parameters) and continues the current one from its last checkpoint.

The pieces: config.py (config, checks), pipeline.py (models and shared pieces), losses.py,
updates.py (learners, optimisers, schedules, compiled updates), held_out.py (evaluation),
plots.py.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp

from mjxlab import jobs
from mjxlab.config import ConfigError
from mjxlab.run import loop as loop_lib
from mjxlab.run.checkpoint import Checkpointer, restore_checkpoint
from mjxlab.run.rundir import RunDir

from . import data as data_lib
from . import query_eval
from .config import E2E_PHASES, MODEL_KEYS, STAGED_PHASES, STEP_UNIT, Config, EvalConfig, PhaseConfig, check, e2e_steps, make_key, schedules
from .held_out import Evaluator, make_slot_reader, targets_report
from .pipeline import build_models, init_params, param_count, param_shapes
from .plots import plot_phases
from .updates import Learner, e2e_optimizer, e2e_program, new_learner, staged_optimizer, staged_program

EvalRequest = jobs.overrides_request(
    "EvalRequest", EvalConfig, module=__name__,
    doc="`mjxlab eval RUN` of a field_graph run: held-out metrics, targets and query accuracy of each finished schedule; "
        "an option left out keeps the run's eval.*")


# ----------------------------------------------------------------------------- phases


class PhaseLog:
    """phases.json: which phases finished, at which step, with which held-out metrics."""

    def __init__(self, run: RunDir):
        self.path = run.path / "phases.json"
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {"done": {}}

    def done(self, phase: str) -> bool:
        return phase in self.data["done"]

    def mark(self, phase: str, info: dict) -> None:
        self.data["done"][phase] = info
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        tmp.replace(self.path)

    def seconds(self) -> float:
        return sum(float(info.get("seconds", 0.0)) for info in self.data["done"].values())


@dataclass
class PhaseSpec:
    name: str
    start: int  # this learner's step at which the phase begins
    end: int  # ... and ends
    offset: int  # step of the phase's first step within its schedule (for logs / data keys)
    log_every: int
    eval_every: int
    checkpoint_every: int


def phase_specs(cfg: Config, schedule: str) -> list[PhaseSpec]:
    specs, offset = [], 0
    if schedule == "staged":
        for name in STAGED_PHASES:
            pc: PhaseConfig = getattr(cfg.train, name)
            specs.append(PhaseSpec(name, 0, pc.steps, offset, pc.log_every, pc.eval_every, pc.checkpoint_every))
            offset += pc.steps
    else:
        e, start = cfg.end_to_end, 0
        for name, n in zip(E2E_PHASES, e2e_steps(cfg)):
            specs.append(PhaseSpec(name, start, start + n, start, e.log_every, e.eval_every, e.checkpoint_every))
            start += n
    return specs


def phase_trainable(spec: PhaseSpec, base: int, learner: Learner, update: Callable, sample: Callable) -> loop_lib.Trainable:
    """One phase for the host loop, counted in optimiser steps over all phases (`base`: the
    schedule's first step). A chunk is `log_every` jitted sample + update steps; the sampler and
    the update stay two programs (the phases and the tests share each compiled update)."""
    first = base + spec.offset - spec.start  # global step of this learner's step 0

    def chunk(state: Learner) -> tuple[Learner, dict]:
        step = int(state.step)  # one read per chunk
        metrics = []
        for _ in range(min(spec.log_every, spec.end - step)):
            state, m = update(state, sample(first + step))
            metrics.append(m)
            step += 1
        mean = jax.tree.map(lambda *xs: jnp.mean(jnp.stack(xs)), *metrics)
        return state, {f"{spec.name}/{k}": v for k, v in mean.items()}

    return loop_lib.Trainable(
        init=lambda: learner,
        chunk=chunk,
        steps=lambda state: first + int(state.step),
        total_steps=first + spec.end,
        chunk_steps=spec.log_every,
        step_unit=STEP_UNIT,
        checkpoint_tree=lambda state: state,
        restore=lambda state, tree: jax.tree.map(jnp.asarray, tree),
        counters=lambda state: {f"{spec.name}/step": int(state.step) - spec.start},
        phase=spec.name,
        advice=f"Lower the phase's learning rate (train.{spec.name}.lr or end_to_end.*lr) or train.grad_clip.",
    )


def phase_loop_config(cfg: Config, spec: PhaseSpec, time_left_s: float) -> loop_lib.LoopConfig:
    in_chunks = lambda steps: -(-steps // spec.log_every) if steps else 0  # noqa: E731
    return loop_lib.LoopConfig(eval_every_chunks=in_chunks(spec.eval_every), checkpoint_every_chunks=max(1, in_chunks(spec.checkpoint_every)),
                               progress_bar=cfg.train.progress_bar, time_limit_s=time_left_s)


def eval_metrics(summary: dict, phase: str) -> dict:
    """The held-out metrics of a loop's summary row (`<phase>/eval/<metric>`), unprefixed."""
    prefix = f"{phase}/eval/"
    return {k[len(prefix):]: v for k, v in summary.items() if k.startswith(prefix)}


def train_schedule(cfg: Config, schedule: str, init: dict, run: RunDir, log: PhaseLog, evaluator: Callable[[], Evaluator],
                   resume: bool, base: int) -> tuple[dict, bool]:
    """Run (or resume) every phase of one schedule: ({phase: held-out metrics}, stopped at the time limit)."""
    data_key = jax.random.fold_in(make_key(cfg, cfg.train.seed), 7)
    sample = data_lib.make_step_sampler(cfg.scenes, cfg.train.batch_size, data_key, cfg.train.scene_pool)
    rng = jax.random.fold_in(make_key(cfg, cfg.train.seed), 11)
    params, results = init, {}
    learner = None
    if schedule == "end_to_end":
        tx, update = e2e_program(cfg)
        learner = new_learner(cfg, params, tx, rng)
    for spec in phase_specs(cfg, schedule):
        if schedule == "staged":
            tx, update = staged_program(cfg, spec.name)
            learner = new_learner(cfg, params, tx, jax.random.fold_in(rng, spec.offset))
        if log.done(spec.name):
            learner = restore_finished(run, spec.name, learner, log)
            results[spec.name] = log.data["done"][spec.name]["metrics"]
            print(f"[{spec.name}] done before: skipped")
            params = learner.params
            continue
        time_left = cfg.train.time_limit_s - log.seconds() if cfg.train.time_limit_s else 0.0
        if cfg.train.time_limit_s and time_left <= 0:
            return results, True
        print(f"[{spec.name}] {spec.end - spec.start} steps")

        def evaluate(state: Learner, chunk_index: int, name: str = spec.name) -> dict:
            return {f"{name}/eval/{k}": v for k, v in evaluator()(state.params).items()}

        learner, summary = loop_lib.run_loop(phase_trainable(spec, base, learner, update, sample),
                                             phase_loop_config(cfg, spec, time_left), run, evaluate, resume=resume,
                                             meta={"schedule": schedule, "phase": spec.name})
        if "stopped_at_time_limit_s" in summary:
            return results, True
        results[spec.name] = eval_metrics(summary, spec.name)
        log.mark(spec.name, {STEP_UNIT: summary[STEP_UNIT], "seconds": summary["train_wall_clock_s"], "metrics": results[spec.name]})
        params = learner.params
    return results, False


def restore_finished(run: RunDir, phase: str, template: Learner, log: PhaseLog) -> Learner:
    ckpt = Checkpointer(run.checkpoints / phase)
    try:
        if ckpt.latest_step() is None:
            raise FileNotFoundError(f"phases.json marks {phase} done but checkpoints/{phase} is empty; "
                                    f"delete {phase} from {log.path} to retrain it")
        learner, _ = ckpt.restore(template)
    finally:
        ckpt.close()
    return jax.tree.map(jnp.asarray, learner)


def schedule_steps(cfg: Config, schedule: str) -> int:
    return sum(s.end - s.start for s in phase_specs(cfg, schedule))


def train(cfg: Config, run: RunDir, resume: bool = False) -> dict:
    check(cfg)
    t0 = time.time()
    init = init_params(cfg, make_key(cfg, cfg.train.seed))
    counts = {k: param_count(init[k]) for k in MODEL_KEYS}
    print("parameters: " + ", ".join(f"{k} {v / 1e6:.3f}M" for k, v in counts.items()))
    log = PhaseLog(run)
    held_out: list[Evaluator] = []  # built once, on the first evaluation (a resumed, finished run needs none)

    def evaluator() -> Evaluator:
        if not held_out:
            held_out.append(Evaluator(cfg))
        return held_out[0]

    summary: dict[str, Any] = {"schedule": cfg.schedule, "parameters": counts}
    base = 0
    for schedule in schedules(cfg):
        results, stopped = train_schedule(cfg, schedule, init, run, log, evaluator, resume, base)
        last = phase_specs(cfg, schedule)[-1].name
        summary[schedule] = {"phases": results, "final": results.get(last)}
        if last in results:
            summary["final_eval"] = {f"{schedule}/{k}": v for k, v in results[last].items()} | summary.get("final_eval", {})
        if stopped:
            summary["stopped_at_time_limit_s"] = cfg.train.time_limit_s
            print(f"time limit of {cfg.train.time_limit_s:.0f} s reached (train.time_limit_s counts every phase, resumed ones too): "
                  f"raise it in {run.path / 'config.yaml'} (0: none), then `mjxlab train --resume {run.path}` continues")
            break
        base += schedule_steps(cfg, schedule)
    plot_phases(run)
    summary["train_seconds"] = time.time() - t0
    (run.path / "final_metrics.json").write_text(json.dumps({k: summary[k] for k in schedules(cfg) if k in summary}, indent=1))
    return summary


# ----------------------------------------------------------------------------- evaluate


def learner_template(cfg: Config, schedule: str, phase: str) -> Learner:
    """The shapes of a phase's learner (traced, not compiled): what its checkpoints restore onto."""
    tx = staged_optimizer(cfg, phase) if schedule == "staged" else e2e_optimizer(cfg)
    key = make_key(cfg, 0)
    return jax.eval_shape(lambda params, k: new_learner(cfg, params, tx, k), param_shapes(cfg, key), key)


def load_final_params(run: RunDir, cfg: Config, schedule: str) -> dict:
    last = phase_specs(cfg, schedule)[-1].name
    if not PhaseLog(run).done(last):
        raise FileNotFoundError(f"{run.path}: the {schedule} schedule has not finished (no completed {last}); "
                                f"finish it with `mjxlab train --resume {run.path}`")
    learner, _ = restore_checkpoint(run.checkpoints / last, learner_template(cfg, schedule, last))
    return learner.params


def params_at_step(run: RunDir, cfg: Config, step: int) -> tuple[str, dict]:
    """(`<schedule>/<phase>@<step>`, the pipeline's parameters) of the checkpoint numbered `step`."""
    kept = {}
    for schedule in schedules(cfg):
        for spec in phase_specs(cfg, schedule):
            ckpt = Checkpointer(run.checkpoints / spec.name)
            kept[spec.name] = ckpt.steps()
            ckpt.close()
            if step in kept[spec.name]:
                learner, _ = restore_checkpoint(run.checkpoints / spec.name, learner_template(cfg, schedule, spec.name), step)
                return f"{schedule}/{spec.name}@{step}", learner.params
    listing = "; ".join(f"{phase}: {', '.join(map(str, steps)) or 'none'}" for phase, steps in kept.items())
    raise ConfigError(f"--checkpoint {step}: no phase kept that step ({STEP_UNIT} over all phases); kept: {listing}")


def pipelines_to_evaluate(run: RunDir, cfg: Config, checkpoint: str) -> dict[str, dict]:
    if checkpoint == "last":
        return {schedule: load_final_params(run, cfg, schedule) for schedule in schedules(cfg)}
    if checkpoint == "best":
        raise ConfigError("field_graph keeps no best checkpoint (each phase ranks its own metrics); "
                          "use --checkpoint last or a step number")
    label, params = params_at_step(run, cfg, int(checkpoint))
    return {label: params}


def evaluate(run: RunDir, request: EvalRequest = EvalRequest(), state: dict[str, dict] | None = None) -> dict:
    """Held-out metrics, the phase targets reached and the query API's accuracy from predicted
    beliefs (query_eval.py) of each finished schedule (or of the request's checkpoint, or of
    `state`: {label: pipeline params} in memory), written to <run>/eval/targets.json."""
    cfg: Config = run.load_config()
    cfg = dataclasses.replace(cfg, eval=jobs.apply_overrides(cfg.eval, request))
    pipelines = state if state is not None else pipelines_to_evaluate(run, cfg, request.checkpoint)
    evaluator = Evaluator(cfg)
    result, query_rows = {}, {}
    for label, params in pipelines.items():
        metrics = evaluator(params)
        result[label] = {"metrics": metrics, "targets": targets_report(cfg, metrics)}
        if cfg.eval.query_scenes > 0:
            queries = query_eval.evaluate(cfg, params, make_slot_reader(cfg), build_models(cfg).field, cfg.eval.query_scenes,
                                          cfg.eval.seed, cfg.eval.query_what_if)
            query_rows[label] = queries.pop("rows")
            result[label]["queries"] = queries
    run.eval.mkdir(exist_ok=True)
    (run.eval / "targets.json").write_text(json.dumps(result, indent=2))
    if query_rows:  # every answer pair, for a closer look
        (run.eval / "query_rows.json").write_text(json.dumps(query_rows, indent=1, default=str))
    return result

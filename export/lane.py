"""Export a lane-keeping policy to ONNX (EyeBot contract lane-v1) and prove it is the same policy.

    mjxlab export RUN_DIR --out policy.onnx [--opset 17] [--quantize int8]

The exported function takes `obs` float32 [N,1,120,160] in [0,1] and returns `mu_u`, `std_u` and
`value` [N,1], pre-tanh. What the model needs beyond that is folded into the graph: average
pooling when it was trained at a lower internal resolution, and the observation normalisation;
the runtime only divides the 8-bit frame by 255. Beside the model goes `<name>.parity.json`:
JAX vs onnxruntime on >= 1000 observations recorded from real rollouts, and both policies driving
the same simulator over the spawn catalogue (the ONNX side through `LanePolicy`, the robot
runtime's own preprocessing and steering decode). A model that breaks the contract is not kept:
`contract.check_model` runs before it is written and `LanePolicy` loads it as the robot will.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import onnx

from mjxlab import config as config_lib
from mjxlab.jobs import option
from mjxlab.run.rundir import RunDir
from mjxlab.tasks.lane_keeping import job as lane_job
from mjxlab.tasks.lane_keeping.env import make_env, resolve_track
from mjxlab_deploy.lanesim import rules
from mjxlab_deploy.lanesim.camera import FRAME_HEIGHT, FRAME_WIDTH
from mjxlab_deploy.lanesim import LaneSim
from mjxlab_deploy.lanesim.world import CONTROL_PERIOD_MS
from mjxlab_deploy.contract import ContractError
from mjxlab_deploy.lane_policy import PREPROCESSING_GRAY_U8, LanePolicy, gray_to_obs, steering_command

from .contract import add_metadata, check_model, ir_to_proto, source_commit

HEIGHT, WIDTH = FRAME_HEIGHT, FRAME_WIDTH  # the lane-v1 contract's frame


@dataclass(frozen=True)
class ExportRequest:
    """`mjxlab export RUN` of a lane_keeping run: ONNX (EyeBot contract lane-v1) + its parity report."""

    out: str = option(help="the .onnx file to write (its .parity.json goes beside it)")
    opset: int = option(17, "ONNX opset (edge runtimes lag: 17 by default)")
    quantize: str = option("", "int8: also a static int8 model, kept if it steers like fp32")
    checkpoint: str = option("last", "last, best or a step number")


def policy_function(cfg, params, obs_stats):
    """obs [N,1,120,160] -> (mu_u, std_u, value) [N,1], with pooling and normalisation inside."""
    head = lane_job.policy_head(cfg)
    cam = cfg.env.camera
    if HEIGHT % cam.height or WIDTH % cam.width or HEIGHT // cam.height != WIDTH // cam.width:
        raise ContractError(f"the policy was trained on {cam.height}x{cam.width} frames; the contract is {HEIGHT}x{WIDTH}, which must be an integer multiple")
    factor = HEIGHT // cam.height

    def fn(obs):
        x = obs
        if factor > 1:
            n = x.shape[0]
            x = x.reshape(n, 1, cam.height, factor, cam.width, factor).mean(axis=(3, 5))
        mu, log_std, value = head.distribution(params, obs_stats, x)
        return mu, jnp.exp(log_std), value[:, None]

    return fn


def metadata(cfg, obs_stats) -> dict[str, str]:
    norm = {"mean": float(obs_stats.mean), "std": float(obs_stats.std)} if cfg.ppo.normalize_observations else None
    return {
        "contract": "lane-v1",
        "steering_limit_deg": str(cfg.env.steer_limit_end_deg),
        "forward_speed_mm_s": str(cfg.env.forward_speed_mm_s),
        "control_period_ms": str(cfg.env.control_period_ms),
        "preprocessing": PREPROCESSING_GRAY_U8,
        "obs_normalization": "none",  # what the runtime must apply: nothing beyond u8/255 ...
        "obs_normalization_in_graph": json.dumps(norm),  # ... because this is folded into the graph
        "internal_resolution": f"{cfg.env.camera.height}x{cfg.env.camera.width}",
        "config_hash": config_lib.config_hash(cfg),
        "commit": source_commit(),
        "producer": "mjxlab.export.lane",
    }


def convert(fn, opset: int) -> onnx.ModelProto:
    from jax2onnx import to_onnx

    model = to_onnx(fn, inputs=[("N", 1, HEIGHT, WIDTH)], opset=opset, model_name="mjxlab_lane_policy",
                    input_names=["obs"], output_names=["mu_u", "std_u", "value"], return_mode="ir")
    return ir_to_proto(model)


# ----------------------------------------------------------------------------- recordings


def record_observations(cfg, fn, count: int, seed: int = 0) -> np.ndarray:
    """>= `count` camera frames from real closed-loop rollouts of the JAX policy (full resolution)."""
    env_cfg = replace(cfg.env, camera=replace(cfg.env.camera, width=WIDTH, height=HEIGHT))
    env = make_env(env_cfg, max_steps=rules.EVAL_MAX_STEPS)
    spawns = jnp.arange(env.num_spawns)
    steps = int(math.ceil(count / env.num_spawns))

    def rollout(rng):
        state = jax.vmap(env.reset_at)(jax.random.split(rng, env.num_spawns), spawns)

        def body(s, _):
            mu, _, _ = fn(s.obs)
            s2 = jax.vmap(env.step)(s, jnp.tanh(mu))  # at the env's final steering limit
            return s2, s.obs

        return jax.lax.scan(body, state, None, steps)[1]

    frames = np.asarray(jax.jit(rollout)(jax.random.PRNGKey(seed)))  # [T, S, 1, H, W]
    return frames.reshape((-1, 1, HEIGHT, WIDTH))[: max(count, env.num_spawns)]


def drive_sim(policies: dict[str, Callable[[np.ndarray], int]], track: str, limit_deg: float, max_steps: int,
              speed_mm_s: float = 150.0) -> tuple[dict[str, list[float]], dict[str, int]]:
    """Deterministic closed loops in the robot-side simulator from every spawn: progress per policy and spawn.

    A policy maps a u8 frame [120, 160] to its steering command (int deg/s). One control period per
    step, as the robot runner's fixed-rate loop runs in sim time, with the step budget of
    `mjxlab eval` (`eval.max_steps`). The first policy drives; each other one is asked for its
    command on the same frames, and where it gave the very same command at every step its loop from
    that spawn is the same loop (the simulator is deterministic), so it is driven on its own only
    from the spawns where a command differed. Also returns, per other policy, that count of spawns.
    """
    sim = LaneSim.from_track_file(resolve_track(track), max_steps=max_steps, steer_limit_deg=limit_deg)
    lead, *others = policies
    progress: dict[str, list[float]] = {name: [] for name in policies}
    redriven = dict.fromkeys(others, 0)
    for spawn in range(len(sim.spawns)):
        agreed = _drive_from(sim, spawn, policies[lead], {name: policies[name] for name in others}, max_steps, speed_mm_s)
        progress[lead].append(sim.progress)
        for name in others:
            if agreed[name]:
                progress[name].append(progress[lead][-1])
            else:
                _drive_from(sim, spawn, policies[name], {}, max_steps, speed_mm_s)
                redriven[name] += 1
                progress[name].append(sim.progress)
    return progress, redriven


def _drive_from(sim: LaneSim, spawn: int, steer, shadows: dict, max_steps: int, speed_mm_s: float) -> dict[str, bool]:
    """One episode from `spawn` steered by `steer`; per shadow policy, whether it gave the same command on every frame."""
    sim.reset(spawn)
    agreed = dict.fromkeys(shadows, True)
    for _ in range(max_steps):
        if sim.episode_done:
            break
        frame = sim.gray_frame()
        command = steer(frame)
        for name, shadow in shadows.items():
            agreed[name] = agreed[name] and shadow(frame) == command
        sim.set_speed(int(round(speed_mm_s)), command)
        sim.advance(CONTROL_PERIOD_MS)
    return agreed


def _progress_summary(progress: list[float]) -> dict:
    return {"progress": progress, "progress_mean": float(np.mean(progress))}


def latency_ms(session, obs: np.ndarray, repeats: int = 200) -> dict:
    x = obs[:1]
    for _ in range(20):
        session.run(None, {"obs": x})
    times = []
    for i in range(repeats):
        x = obs[i % len(obs)][None]
        t = time.perf_counter()
        session.run(None, {"obs": x})
        times.append((time.perf_counter() - t) * 1000)
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99))}


def quantize_int8(fp32_path: Path, out: Path, calibration: np.ndarray) -> Path:
    """Static QDQ int8 quantisation with onnxruntime's tools, calibrated on recorded frames.

    Inputs and outputs stay float32 (the contract); the fp32 model's metadata is carried over.
    """
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self, frames):
            self.frames = iter(frames)

        def get_next(self):
            frame = next(self.frames, None)
            return None if frame is None else {"obs": frame[None]}

    prepped = out.with_suffix(".prep.onnx")
    quant_pre_process(str(fp32_path), str(prepped), skip_symbolic_shape=True)
    quantize_static(str(prepped), str(out), Reader(calibration[:200]), quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)
    prepped.unlink(missing_ok=True)
    meta = {p.key: p.value for p in onnx.load(str(fp32_path), load_external_data=False).metadata_props}
    onnx.save(add_metadata(onnx.load(str(out)), {**meta, "quantization": "int8_qdq_static_per_channel"}), out)
    return out


def write_checked(model: onnx.ModelProto, out: Path, opset: int) -> LanePolicy:
    """Check, write, and load as the robot will; a model that fails is not left at `out`."""
    check_model(model, opset)
    onnx.save(model, out)
    try:
        return LanePolicy(out)
    except ContractError as err:
        out.unlink(missing_ok=True)
        raise ContractError(f"export: the deploy runtime rejects the model: {err}") from None


def _mu(run, frames: np.ndarray, batch: int = 256) -> np.ndarray:
    return np.concatenate([np.asarray(run(frames[i : i + batch])) for i in range(0, len(frames), batch)])


# ----------------------------------------------------------------------------- entry point


def export_run(run: RunDir, out: Path, opset: int = 17, quantize: str | None = None, checkpoint: str | int | None = "last",
               parity_observations: int = 1000, closed_loop: bool = True) -> dict:
    """The run's checkpoint (last | best | STEP), seed 0, to `out`, with its parity report."""
    cfg = run.load_config()
    params, obs_stats = lane_job.restore_policy(run, cfg, checkpoint=checkpoint)
    step = lane_job.checkpoint_meta(run, "last" if checkpoint is None else str(checkpoint)).get("env_steps")
    at = f" (env_steps {step:,})" if isinstance(step, int) else ""
    print(f"exporting checkpoint {checkpoint or 'last'}{at}, seed 0, to {out} (ONNX opset {opset}) ...", flush=True)
    return export_policy(cfg, params, obs_stats, out, opset=opset, quantize=quantize,
                         parity_observations=parity_observations, closed_loop=closed_loop)


def export(run: RunDir, request: ExportRequest) -> dict:
    """`mjxlab export RUN --out FILE`."""
    return export_run(run, Path(request.out), opset=request.opset, quantize=request.quantize or None, checkpoint=request.checkpoint)


def on_finish(run: RunDir, cfg: Any) -> dict | None:
    """The export `mjxlab train` makes at the end when `export.on_finish`: export/policy.onnx."""
    if not cfg.export.on_finish:
        return None
    return export_run(run, out=run.export / "policy.onnx", opset=cfg.export.opset, parity_observations=cfg.export.parity_observations)


def export_policy(cfg, params, obs_stats, out: Path, opset: int = 17, quantize: str | None = None,
                  parity_observations: int = 1000, closed_loop: bool = True) -> dict:
    """Convert, check, write `out` and its `<stem>.parity.json`; returns the parity report."""
    import onnxruntime as ort

    if quantize not in (None, "int8"):
        raise ValueError(f"--quantize {quantize!r}: only int8 is supported")
    fn = policy_function(cfg, params, obs_stats)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.time()
    say = lambda text: print(f"  {text} [{time.time() - started:.0f} s]", flush=True)  # noqa: E731
    policy = write_checked(add_metadata(convert(fn, opset), metadata(cfg, obs_stats)), out, opset)
    say(f"converted; contract lane-v1 checked and loaded as the robot loads it: {out}")
    session = policy.session  # the robot runtime's own session (one thread, CPU)

    jit_fn = jax.jit(fn)
    frames = record_observations(cfg, jit_fn, parity_observations)
    jax_mu = _mu(lambda x: jit_fn(x)[0], frames)
    onnx_mu = _mu(lambda x: session.run(["mu_u"], {"obs": x})[0], frames)
    limit = policy.steering_limit_deg
    max_diff = float(np.max(np.abs(jax_mu - onnx_mu)))
    say(f"parity on {len(frames)} frames recorded from closed-loop rollouts: max |mu_u JAX - ONNX| {max_diff:.1e} "
        f"({'ok' if max_diff <= 1e-5 else 'NOT ok'}, <= 1e-5)")
    report: dict[str, Any] = {
        "model": str(out),
        "opset": opset,
        "metadata": policy.metadata,
        "runtime": {"onnxruntime": ort.__version__, "onnx": onnx.__version__, "jax": jax.__version__},
        "observations": int(len(frames)),
        "max_abs_diff_mu_u": max_diff,
        "fp32_parity_ok": bool(max_diff <= 1e-5),
        "latency_fp32_1thread": latency_ms(session, frames),
    }
    # The ONNX side decodes through the robot runtime (LanePolicy.preprocess/act); the JAX side
    # gets the same u8/255 frame and the same int(clip(limit * tanh(mu))).
    max_steps = cfg.eval.max_steps
    drive = lambda policies: drive_sim(policies, cfg.env.track, limit, max_steps, cfg.env.forward_speed_mm_s)  # noqa: E731
    if closed_loop:
        progress, redriven = drive({
            "onnx": lambda f: policy.act(policy.preprocess(f)).steer_cmd,
            "jax": lambda f: steering_command(float(np.asarray(jit_fn(gray_to_obs(f))[0])[0, 0]), limit)[0],
        })
        onnx_cl, jax_cl = _progress_summary(progress["onnx"]), _progress_summary(progress["jax"])
        diff = abs(jax_cl["progress_mean"] - onnx_cl["progress_mean"])
        spawns = len(onnx_cl["progress"])
        say(f"closed loop in the robot-side simulator from {spawns} spawns: mean progress JAX "
            f"{jax_cl['progress_mean']:.3f}, ONNX {onnx_cl['progress_mean']:.3f} ({'ok' if diff <= 0.02 else 'NOT ok'}, within 0.02); "
            f"the same command on every frame from {spawns - redriven['jax']} of {spawns} spawns")
        report["closed_loop"] = {
            "track": str(cfg.env.track), "spawns": spawns, "max_steps": max_steps,
            "jax_progress": jax_cl["progress"], "onnx_progress": onnx_cl["progress"],
            "jax_progress_mean": jax_cl["progress_mean"], "onnx_progress_mean": onnx_cl["progress_mean"],
            "abs_diff_mean_progress": float(diff), "ok": bool(diff <= 0.02),
            "spawns_with_identical_commands": spawns - redriven["jax"],
        }
    if quantize == "int8":
        q_path = quantize_int8(out, out.with_name(out.stem + ".int8.onnx"), frames)
        q_policy = write_checked(onnx.load(str(q_path)), q_path, opset)
        q_mu = _mu(lambda x: q_policy.session.run(["mu_u"], {"obs": x})[0], frames)
        angle = lambda mu: limit * np.tanh(mu)  # noqa: E731
        int8: dict[str, Any] = {
            "model": str(q_path),
            "p99_abs_diff_steering_deg": float(np.percentile(np.abs(angle(q_mu) - angle(onnx_mu)), 99)),
            "max_abs_diff_steering_deg": float(np.max(np.abs(angle(q_mu) - angle(onnx_mu)))),
            "latency_int8_1thread": latency_ms(q_policy.session, frames),
        }
        if closed_loop:
            int8.update(_progress_summary(drive({"int8": lambda f: q_policy.act(q_policy.preprocess(f)).steer_cmd})[0]["int8"]))
            int8["abs_diff_mean_progress_vs_fp32"] = float(abs(int8["progress_mean"] - report["closed_loop"]["onnx_progress_mean"]))
        int8["latency_gain"] = report["latency_fp32_1thread"]["p50_ms"] / max(int8["latency_int8_1thread"]["p50_ms"], 1e-9)
        # keep int8 only if it holds up: steering within 2 deg at p99 and the same closed-loop progress
        int8["keep"] = bool(int8["p99_abs_diff_steering_deg"] <= 2.0 and int8.get("abs_diff_mean_progress_vs_fp32", 0.0) <= 0.02)
        if not int8["keep"]:  # out of the *.onnx set a robot scans, still there to inspect
            rejected = q_path.with_name(q_path.name + ".rejected")
            q_path.replace(rejected)
            int8["model"] = str(rejected)
        report["int8"] = int8
        say(f"int8: p99 steering diff {int8['p99_abs_diff_steering_deg']:.2f} deg, {int8['latency_gain']:.2f}x faster; "
            + ("kept" if int8["keep"] else "rejected (steers unlike fp32)") + f": {int8['model']}")
    parity = out.with_suffix(".parity.json")
    report["files"] = [str(out), str(parity)] + ([report["int8"]["model"]] if "int8" in report else [])
    parity.write_text(json.dumps(report, indent=1))
    say(f"parity report: {parity}")
    return report

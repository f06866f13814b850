"""Export an ACT arm policy to ONNX (the arm contract of `mjxlab_deploy.arm`) and prove it is the same policy.

    mjxlab export RUN_DIR --out act.onnx [--opset 17] [--checkpoint last|STEP]

The exported function is the deployable `predict_chunk` with z = 0:

* input `image`: float32 [N, 3, H, W], RGB in [0, 1] (the JPEG decoded and bilinear-resized to
  H x W, then / 255: `policy_runner.decode_jpeg`, exactly what the server feeds);
* input `state`: float32 [N, 5], the joint state (last command) in servo degrees;
* output `actions`: float32 [N, chunk, 5], joint targets in servo degrees.

Every normalisation is folded into the graph (ImageNet mean/std on the image, the run's
per-joint state/action mean/std), so the runtime does nothing beyond u8 / 255; the metadata
states what was folded in (`*_in_graph`) for anyone reading the file. Beside the model goes
`<stem>.parity.json`: JAX vs onnxruntime on recorded observations (the run's demonstration
frames, decoded as the Pi decodes them), the max abs difference in degrees. Before it is checked
the graph goes through `mjxlab_deploy.arm.graph_passes.fold_exact` (the backbone's frozen batch
norm folded into its convolutions, the stem's pad into its pool: the same numbers in 0.81-0.87x
the inference time of the seed-size model on a 2-core CPU, timed interleaved), so the
parity is that of the file the server runs. A model that breaks
the contract is not kept: `contract.check_model` runs before it is written, and
`mjxlab_deploy.arm.policy_runner.ArmPolicy` loads it as the server will.

Conversion notes (jax2onnx 0.17): the ResNet stem's max pool is written as an explicit -inf
pad + VALID pool (`mjxlab.bc.act.max_pool_3x3_stride2`, the same numbers as before); frozen
batch norm, attention (einsum + softmax), layer norm and the learned queries convert as they are.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import onnx

from mjxlab import config as config_lib
from mjxlab.bc.act import ACT, IMAGENET_MEAN, IMAGENET_STD, ACTConfig, Normalizer, param_count, predict_chunk
from mjxlab.jobs import option
from mjxlab.run.rundir import RunDir
from mjxlab.tasks.arm import demos as demos_lib
from mjxlab.tasks.arm import job
from mjxlab.tasks.arm.arm import HOME_DEG, LIMITS_DEG
from mjxlab_deploy.arm import JOINT_NAMES, NUM_JOINTS
from mjxlab_deploy.arm.graph_passes import fold_exact
from mjxlab_deploy.contract import Contract, ContractError, TensorSpec
from mjxlab_deploy.onnx_model import check_probe

from .contract import add_metadata, check_model, source_commit

CONTRACT_NAME = "arm-act-v1"
PREPROCESSING_RGB_U8 = "rgb_u8_div255_nchw_bilinear_resize"
PARITY_TOLERANCE_DEG = 1e-4


@dataclass(frozen=True)
class ExportRequest:
    """`mjxlab export RUN` of an act_arm run: fp32 ONNX (arm contract) + its parity report."""

    out: str = option(help="the .onnx file to write (its .parity.json goes beside it)")
    opset: int = option(17, "ONNX opset")
    checkpoint: str = option("last", "last or a step number")


def arm_contract(cfg: ACTConfig) -> Contract:
    """What `mjxlab_deploy.arm.policy_runner.validate_io` accepts, for this model's sizes."""
    return Contract(
        name=CONTRACT_NAME,
        inputs=(TensorSpec("image", "float32", (None, 3, cfg.image_height, cfg.image_width)),
                TensorSpec("state", "float32", (None, NUM_JOINTS))),
        outputs=(TensorSpec("actions", "float32", (None, cfg.chunk_size, NUM_JOINTS)),),
    )


def policy_function(model: ACT, variables: dict, norm: Normalizer) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """image [N, 3, H, W] in [0, 1] + state [N, 5] deg -> actions [N, chunk, 5] deg (z = 0)."""
    if model.cfg.state_dim != NUM_JOINTS:
        raise ContractError(f"model.state_dim is {model.cfg.state_dim}; the arm contract has {NUM_JOINTS} joints")
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}

    def fn(image, state):
        return predict_chunk(model, variables, norm, jnp.transpose(image, (0, 2, 3, 1)), state)

    return fn


def metadata(cfg: Any, norm: Normalizer, params: int) -> dict[str, str]:
    """The props `policy_runner.parse_spec` requires, plus what a reader needs to trust the file."""
    m = cfg.model
    folded = {k: np.asarray(getattr(norm, k)).round(6).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")}
    return {
        "contract": CONTRACT_NAME,
        "chunk_size": str(m.chunk_size),
        "image_height": str(m.image_height),
        "image_width": str(m.image_width),
        "joint_limits_deg": json.dumps(np.asarray(LIMITS_DEG).tolist()),
        "control_hz": str(float(cfg.env.control_hz)),  # the demos' rate; the server may run slower (seed: 5 Hz)
        "home_deg": json.dumps(np.asarray(HOME_DEG).tolist()),
        "joint_names": json.dumps(list(JOINT_NAMES)),
        "units": "servo_deg",
        "preprocessing": PREPROCESSING_RGB_U8,
        "normalization": "none",  # what the runtime must apply: nothing beyond u8 / 255 ...
        "image_normalization_in_graph": json.dumps({"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}),
        "joint_normalization_in_graph": json.dumps(folded),  # ... because both are folded into the graph
        "latent": "zero",
        "temporal_ensembling": json.dumps({"k": float(cfg.eval.ensemble_k), "gripper": "latest (never averaged)"}),
        "params": str(params),
        "config_hash": config_lib.config_hash(cfg),
        "commit": source_commit(),
        "producer": "mjxlab.export.act",
    }


def convert(fn: Callable, cfg: ACTConfig, opset: int) -> onnx.ModelProto:
    from jax2onnx import to_onnx

    return to_onnx(fn, inputs=[("N", 3, cfg.image_height, cfg.image_width), ("N", NUM_JOINTS)], opset=opset,
                   model_name="mjxlab_act_arm_policy", input_names=["image", "state"], output_names=["actions"])


def write_checked(model: onnx.ModelProto, out: Path, opset: int, contract: Contract):
    """Check, write, and load as the server will (`ArmPolicy`, then a batch-2 probe run);
    a model that fails is not left at `out`."""
    from mjxlab_deploy.arm.policy_runner import ArmPolicy, PolicyLoadError

    check_model(model, opset, contract)
    onnx.save(model, out)
    try:
        policy = ArmPolicy(str(out), threads=1)
        problems = check_probe(policy.session, contract)
        if problems:
            raise PolicyLoadError("; ".join(problems))
    except PolicyLoadError as err:
        out.unlink(missing_ok=True)
        raise ContractError(f"export: the arm runtime rejects the model: {err}") from None
    return policy


# ----------------------------------------------------------------------------- observations


def recorded_observations(run: RunDir, cfg: Any, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to `count` (image [3, H, W] in [0, 1], state [5] deg) pairs from the run's demonstrations:
    `<run>/episodes` when training wrote them (decoded with the Pi's `decode_jpeg`), otherwise the
    same scripted demos regenerated from the config (deterministic in `demos.seed`)."""
    m = cfg.model
    if (run.path / "episodes").exists():
        data = demos_lib.read_episodes(run.path / "episodes", m.image_height, m.image_width)
    else:
        data = job.load_demos(cfg)
    e_idx, t_idx = np.nonzero(np.arange(data["state"].shape[1])[None] < data["length"][:, None])
    pick = np.linspace(0, len(e_idx) - 1, min(count, len(e_idx))).round().astype(int)
    images = data["image"][e_idx[pick], t_idx[pick]].transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    return np.ascontiguousarray(images), data["state"][e_idx[pick], t_idx[pick]].astype(np.float32)


def _batched(fn: Callable, images: np.ndarray, states: np.ndarray, batch: int) -> np.ndarray:
    return np.concatenate([np.asarray(fn(images[i : i + batch], states[i : i + batch])) for i in range(0, len(images), batch)])


# ----------------------------------------------------------------------------- entry points


def export_policy(cfg: Any, model: ACT, variables: dict, norm: Normalizer, out: Path, images: np.ndarray,
                  states: np.ndarray, opset: int = 17, batch: int = 16) -> dict:
    """Convert, check, write `out` and its `<stem>.parity.json`; returns the parity report.
    `images` [N, 3, H, W] in [0, 1] and `states` [N, 5] deg are the parity observations."""
    import onnxruntime as ort

    c = model.cfg
    if images.ndim != 4 or images.shape[1:] != (3, c.image_height, c.image_width):
        raise ValueError(f"parity images must be [N, 3, {c.image_height}, {c.image_width}], got {list(images.shape)}")
    if states.shape != (len(images), NUM_JOINTS):
        raise ValueError(f"parity states must be [{len(images)}, {NUM_JOINTS}], got {list(states.shape)}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fn = policy_function(model, variables, norm)
    n_params = param_count(variables["params"])
    t0 = time.time()
    onnx_model, folds = fold_exact(add_metadata(convert(fn, c, opset), metadata(cfg, norm, n_params)))
    convert_s = time.time() - t0
    policy = write_checked(onnx_model, out, opset, arm_contract(c))
    session = policy.session

    jax_actions = _batched(jax.jit(fn), images, states, batch)
    onnx_actions = _batched(lambda x, s: session.run(["actions"], {"image": x, "state": s})[0], images, states, batch)
    diff = np.abs(jax_actions - onnx_actions)
    max_diff = float(diff.max())
    report: dict[str, Any] = {
        "model": str(out),
        "contract": CONTRACT_NAME,
        "opset": opset,
        "metadata": {p.key: p.value for p in onnx_model.metadata_props},
        "runtime": {"onnxruntime": ort.__version__, "onnx": onnx.__version__, "jax": jax.__version__},
        "params": n_params,
        "params_in_graph": n_params - param_count(variables["params"].get("cvae", {})),  # the CVAE encoder is training-only
        "model_bytes": out.stat().st_size,
        "convert_seconds": round(convert_s, 2),
        "graph_passes": folds,
        "observations": int(len(images)),
        "max_abs_diff_actions_deg": max_diff,
        "max_abs_diff_actions_deg_per_joint": diff.max(axis=(0, 1)).tolist(),
        "actions_range_deg": [float(jax_actions.min()), float(jax_actions.max())],
        "parity_tolerance_deg": PARITY_TOLERANCE_DEG,
        "fp32_parity_ok": bool(max_diff <= PARITY_TOLERANCE_DEG),
        "latency_fp32_1thread": _latency(session, images, states),
    }
    out.with_suffix(".parity.json").write_text(json.dumps(report, indent=1))
    return report


def _latency(session, images: np.ndarray, states: np.ndarray, repeats: int = 20) -> dict:
    """One-frame inference time on one thread, p50/p99 (after 3 warm-up runs)."""
    feed = lambda i: {"image": images[i % len(images)][None], "state": states[i % len(states)][None]}  # noqa: E731
    for i in range(3):
        session.run(["actions"], feed(i))
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        session.run(["actions"], feed(i))
        times.append((time.perf_counter() - t) * 1e3)
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99)), "runs": repeats}


def export_run(run: RunDir, out: Path, opset: int = 17, checkpoint: str | int | None = "last", parity_observations: int = 256) -> dict:
    """The run's checkpoint (last | STEP) to `out`, parity-checked on its recorded frames."""
    cfg, model, variables, norm = job.load_policy(run, checkpoint=checkpoint)
    images, states = recorded_observations(run, cfg, parity_observations)
    return export_policy(cfg, model, variables, norm, out, images, states, opset=opset)


def export(run: RunDir, request: ExportRequest) -> dict:
    """`mjxlab export RUN --out FILE`."""
    return export_run(run, Path(request.out), opset=request.opset, checkpoint=request.checkpoint)

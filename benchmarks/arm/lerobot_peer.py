"""The peer of issue #7 (point 2): LeRobot's ACT (lerobot 0.6.1, PyTorch) trained on our arm demos.

    python benchmarks/arm/lerobot_peer.py --episodes DIR [--config configs/act_arm.yaml]
        [--steps 1000] [--batch-size 8] [--warmup 100] [--window 100] [--holdout 5]
        [--image 480x640] [--device cuda] [--out peer.json] [key=value ...]

It builds `lerobot.policies.act.modeling_act.ACTPolicy` from our config's `model.*` settings
(mapped one to one, table below), feeds it our episode folders (read with our own
`read_episodes`, the decoder the Pi runtime uses), trains it the way `lerobot-train` does a step
(`update_policy`: forward, backward, clip the gradient norm at 10, AdamW step, zero_grad,
`loss.item()`/`grad_norm.item()`; cudnn.benchmark and TF32 matmuls on, as `lerobot-train` sets
them) and measures steady-state steps/s: `--warmup` steps first, then the device synchronised
and the clock started; also a rate per `--window` steps, to show the steady state. Replay error
is our definition (tasks/arm/evaluate.py `replay_error`: the chunk's first action against the
recorded one, at every frame, with z = 0: mean |error| over the 4 arm joints in degrees, gripper
open/closed agreement at the mid angle), on the held-out episodes (the last `--holdout` of the
sorted episode folders; act_vs_lerobot.py holds out the same ones for ours) and on the first
`eval.replay_episodes` training episodes.

Config mapping (ours `model.*` -> LeRobot `ACTConfig`):

    chunk_size -> chunk_size (and n_action_steps = chunk_size)   d_model -> dim_model
    n_heads -> n_heads          d_model * ff_mult -> dim_feedforward (1024 at the seed's sizes)
    cvae_layers -> n_vae_encoder_layers    fuser_layers -> n_encoder_layers
    decoder_layers -> n_decoder_layers     latent_dim -> latent_dim    dropout -> dropout
    kl_weight -> kl_weight (see `--kl`)    train.lr -> optimizer_lr    train.backbone_lr ->
    optimizer_lr_backbone    train.weight_decay -> optimizer_weight_decay    train.grad_clip ->
    the clip norm (AdamWConfig.grad_clip_norm, 10 in both)    image_height/width -> the
    VISUAL feature's shape    state_dim -> the STATE and ACTION features' shape
    vision_backbone "resnet18", pre_norm False, relu, use_vae True, n_obs_steps 1, no temporal
    ensembling in training (both).

What cannot match (each is also written into the JSON under "not_matched"):

* backbone weights: LeRobot's default is torchvision's ImageNet ResNet-18; that download is
  impossible offline, so `pretrained_backbone_weights=None` (random init) - as ours by default;
* backbone width: torchvision's ResNet-18 is always 64 wide; ours has `backbone_width` (8 in the
  quick config), so below 64 the two backbones differ in size (only the seed's 64 matches);
* frozen batch norm: torchvision's FrozenBatchNorm2d keeps the affine scale/bias as buffers
  (not trained, not counted as parameters); ours keeps mean/var frozen but trains scale/bias
  (9,600 parameters at width 64). Both counts are reported;
* positional embeddings: LeRobot adds them to queries and keys in every layer (DETR style) and
  uses a fixed sinusoid in the CVAE encoder and a decoder input of zeros plus learned query
  positions; ours adds a learned CVAE position table and the 2-D sinusoid once at the input and
  feeds the learned queries in. LeRobot's decoder ends in a LayerNorm; ours does not;
* KL term: LeRobot sums the KL over the latent dims and averages over the batch; ours averages
  over both. `--kl objective` (default) passes kl_weight / latent_dim so that the two losses
  are the same function; `--kl value` passes our kl_weight as is (10x32 = 320 per-dim weight);
* numerics: PyTorch eager with TF32 matmuls (lerobot-train's setting) and cudnn autotuning vs
  XLA's default precision; ours runs `log_every` steps per jitted lax.scan and syncs once per
  chunk, LeRobot's loop syncs every step (its `.item()` calls): that is each framework's loop;
* data: both sample (episode, frame) pairs uniformly from arrays already on the device and pad
  past the episode end with the last action (`action_is_pad`); LeRobot's own dataset loader
  (LeRobotDataset + DataLoader, video decoding) is not used and not timed;
* normalisation: LeRobot normalises in its processor pipeline; here the same MEAN_STD arithmetic
  is done on the device with our statistics (our `Normalizer.fit`, std floored at 1e-2) and the
  image is ImageNet-normalised, as ours (LeRobot's VISUAL MEAN_STD with ImageNet stats).

torch and lerobot are imported only here; JAX, which `read_episodes` pulls in, is kept on the
CPU (JAX_PLATFORMS=cpu) so that it cannot take GPU memory from PyTorch.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # before anything imports jax: the GPU is PyTorch's here

import numpy as np  # noqa: E402

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # mjxlab.bc.act.IMAGENET_MEAN / _STD (imported below, checked)
IMAGENET_STD = (0.229, 0.224, 0.225)


def parse_image(s: str) -> tuple[int, int]:
    h, w = s.lower().split("x")
    return int(h), int(w)


def split_episodes(data: dict, holdout: int) -> tuple[dict, dict, int]:
    """(train, held-out, holdout used): the last `holdout` episodes are held out (at least one
    episode stays for training). act_vs_lerobot.py uses this same function for ours."""
    n = int(data["length"].shape[0])
    k = max(0, min(int(holdout), n - 1))
    train = {key: v[: n - k] for key, v in data.items()}
    held = {key: v[n - k:] for key, v in data.items()}
    return train, held, k


def replay_frames(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every recorded (episode, frame) pair, in the order tasks/arm/evaluate.replay_error uses."""
    return np.nonzero(np.arange(data["state"].shape[1])[None] < data["length"][:, None])


def replay_metrics(pred: np.ndarray, true: np.ndarray) -> dict:
    """tasks/arm/evaluate.replay_error's figures from first actions `pred` and recorded `true` [N, 5] deg."""
    from mjxlab.tasks.arm.evaluate import GRIPPER_INDEX, GRIPPER_MID_DEG

    joint_err = np.abs(pred[:, :4] - true[:, :4])
    grip_ok = (pred[:, GRIPPER_INDEX] < GRIPPER_MID_DEG) == (true[:, GRIPPER_INDEX] < GRIPPER_MID_DEG)
    return {"replay_joint_error_deg": float(joint_err.mean()), "replay_joint_error_deg_per_joint": joint_err.mean(0).tolist(),
            "replay_gripper_accuracy": float(grip_ok.mean()), "replay_frames": int(len(pred))}


def lerobot_config(cfg, device: str, kl: str):
    """LeRobot's ACTConfig with our `model.*` / `train.*` settings (mapping in the module doc)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig as LRConfig

    m, t = cfg.model, cfg.train
    kl_weight = m.kl_weight / m.latent_dim if kl == "objective" else m.kl_weight
    return LRConfig(
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, m.image_height, m.image_width)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (m.state_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (m.state_dim,))},
        device=device, push_to_hub=False,
        n_obs_steps=1, chunk_size=m.chunk_size, n_action_steps=m.chunk_size,
        vision_backbone="resnet18", pretrained_backbone_weights=None, replace_final_stride_with_dilation=False,
        pre_norm=False, dim_model=m.d_model, n_heads=m.n_heads, dim_feedforward=m.d_model * m.ff_mult,
        feedforward_activation="relu", n_encoder_layers=m.fuser_layers, n_decoder_layers=m.decoder_layers,
        use_vae=True, latent_dim=m.latent_dim, n_vae_encoder_layers=m.cvae_layers, temporal_ensemble_coeff=None,
        dropout=m.dropout, kl_weight=kl_weight,
        optimizer_lr=t.lr, optimizer_lr_backbone=t.backbone_lr, optimizer_weight_decay=t.weight_decay,
    )


def not_matched(cfg, kl: str) -> list[str]:
    m = cfg.model
    out = ["backbone weights: random init in both (LeRobot's ImageNet ResNet-18 cannot be downloaded offline)",
           "frozen BN: torchvision keeps BN scale/bias frozen buffers; ours trains them (counted in ours' params)",
           "positional embeddings: LeRobot adds them to q/k in every layer, fixed sinusoid in the CVAE encoder, "
           "zero decoder input + learned query pos; ours adds learned CVAE pos / 2-D sinusoid once at the input",
           "LeRobot's decoder has a final LayerNorm; ours has none",
           "LeRobot syncs every step (loss.item, grad_norm.item as lerobot-train); ours syncs once per jitted chunk",
           "PyTorch eager + TF32 matmuls + cudnn.benchmark (lerobot-train) vs XLA default precision",
           "data: both sample from device arrays; LeRobotDataset/DataLoader not used",
           "normalisation: LeRobot's MEAN_STD arithmetic done by hand with our Normalizer statistics (no processor pipeline)"]
    out.append(f"KL: LeRobot sums over latent dims; kl_weight passed = {m.kl_weight}/{m.latent_dim} (same objective)" if kl == "objective"
               else f"KL: LeRobot sums over latent dims; kl_weight passed as is ({m.kl_weight}): {m.latent_dim}x ours per dim")
    if m.backbone_width != 64:
        out.append(f"backbone width: ours {m.backbone_width}, torchvision's ResNet-18 always 64 (sizes differ)")
    if m.ff_mult * m.d_model != m.d_model * 4:
        out.append(f"ff width {m.d_model * m.ff_mult}")
    return out


class Peer:
    """LeRobot's ACTPolicy + AdamW, with our data on the device and our normalisation."""

    def __init__(self, cfg, train_data: dict, norm: dict, device: str, kl: str, seed: int):
        import torch

        from lerobot.policies.act.modeling_act import ACTPolicy

        self.torch, self.cfg, self.device = torch, cfg, torch.device(device)
        torch.manual_seed(seed)
        if self.device.type == "cuda":  # what lerobot-train sets (cudnn_deterministic=False)
            torch.backends.cudnn.benchmark = True
            torch.backends.cuda.matmul.allow_tf32 = True
        self.lr_cfg = lerobot_config(cfg, device, kl)
        self.policy = ACTPolicy(self.lr_cfg).to(self.device)
        preset = self.lr_cfg.get_optimizer_preset()  # AdamWConfig(lr, weight_decay); grad_clip_norm 10
        self.grad_clip = float(cfg.train.grad_clip)
        self.optimizer = preset.build(self.policy.get_optim_params())
        self.optimizer_info = {"name": type(self.optimizer).__name__, "lr": preset.lr, "betas": list(preset.betas), "eps": preset.eps,
                               "weight_decay": preset.weight_decay, "grad_clip_norm": self.grad_clip,
                               "lerobot_preset_grad_clip_norm": preset.grad_clip_norm}
        dev = self.device
        t = lambda x, dt=None: torch.as_tensor(np.ascontiguousarray(x), device=dev, dtype=dt)  # noqa: E731
        self.image = t(train_data["image"])  # uint8 [E, T, H, W, 3] on the device, as ours
        self.state = t(train_data["state"], torch.float32)
        self.action = t(train_data["action"], torch.float32)
        self.length = t(train_data["length"], torch.int64)
        self.norm = {k: t(v, torch.float32) for k, v in norm.items()}
        self.img_mean = torch.tensor(IMAGENET_MEAN, device=dev).view(1, 3, 1, 1)
        self.img_std = torch.tensor(IMAGENET_STD, device=dev).view(1, 3, 1, 1)
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(seed)
        self.chunk = cfg.model.chunk_size

    # ------------------------------------------------------------------ data

    def image_in(self, img_u8):
        """uint8 [B, H, W, 3] -> ImageNet-normalised float [B, 3, H, W] (ours: preprocess_image(x / 255))."""
        x = img_u8.permute(0, 3, 1, 2).float().div_(255.0)
        return (x - self.img_mean) / self.img_std

    def sample_batch(self, batch_size: int) -> dict:
        """Ours' sample_batch: uniform episode, uniform frame in it, the next `chunk` actions padded
        with the last one past the end (action_is_pad True there)."""
        torch = self.torch
        n = self.length.shape[0]
        e = torch.randint(0, n, (batch_size,), device=self.device, generator=self.gen)
        length = self.length[e]
        t = torch.floor(torch.rand((batch_size,), device=self.device, generator=self.gen) * length).long()
        idx = t[:, None] + torch.arange(self.chunk, device=self.device)[None]
        pad = idx >= length[:, None]
        idx = torch.minimum(idx, length[:, None] - 1)
        nm = self.norm
        return {"observation.image": self.image_in(self.image[e, t]),
                "observation.state": (self.state[e, t] - nm["state_mean"]) / nm["state_std"],
                "action": (self.action[e[:, None], idx] - nm["action_mean"]) / nm["action_std"],
                "action_is_pad": pad}

    # ------------------------------------------------------------------ train

    def step(self, batch_size: int) -> dict:
        """One lerobot-train `update_policy` step (no accelerate wrapper, no AMP: use_amp False)."""
        torch = self.torch
        self.policy.train()
        batch = self.sample_batch(batch_size)
        loss, out = self.policy.forward(batch)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.grad_clip)
        self.optimizer.step()
        self.optimizer.zero_grad()
        return {"loss": loss.item(), "grad_norm": grad_norm.item(), "l1": out.get("l1_loss"), "kl_sum": out.get("kld_loss")}

    def sync(self):
        if self.device.type == "cuda":
            self.torch.cuda.synchronize(self.device)

    def train(self, steps: int, batch_size: int, warmup: int, window: int) -> dict:
        """`steps` optimiser steps; the first `warmup` are not timed (cudnn autotuning, allocator)."""
        warmup = max(0, min(warmup, steps - 1))
        logs, windows, acc = [], [], []
        t_start = time.perf_counter()
        t0 = t_mark = None
        mark = warmup
        for i in range(steps):
            if i == warmup:
                self.sync()
                t0 = t_mark = time.perf_counter()
            acc.append(self.step(batch_size))
            if (i + 1) % window == 0 or i + 1 == steps:
                row = {"step": i + 1, **{k: float(np.mean([a[k] for a in acc])) for k in acc[0] if acc[0][k] is not None}}
                if i + 1 > warmup:  # the rate of the timed steps since the last mark
                    self.sync()
                    now = time.perf_counter()
                    windows.append({"step": i + 1, "steps_per_s": (i + 1 - mark) / (now - t_mark)})
                    t_mark, mark = now, i + 1
                logs.append(row)
                print(f"[peer] step {i + 1}: loss {row['loss']:.4f}  l1 {row.get('l1', float('nan')):.4f}", flush=True)
                acc = []
        self.sync()
        t1 = time.perf_counter()
        timed = steps - warmup
        return {"steps": steps, "warmup_steps": warmup, "timed_steps": timed, "steps_per_s": timed / (t1 - t0),
                "train_seconds": t1 - t_start, "window_steps_per_s": windows, "log": logs,
                "final": logs[-1] if logs else {}}

    # ------------------------------------------------------------------ replay

    def replay(self, data: dict, batch: int) -> dict:
        """Our replay error (z = 0, the chunk's first action, degrees) over every frame of `data`."""
        torch = self.torch
        e_idx, t_idx = replay_frames(data)
        preds = []
        nm = {k: v.cpu().numpy() for k, v in self.norm.items()}
        self.policy.eval()
        with torch.inference_mode():
            for lo in range(0, len(e_idx), batch):
                e, t = e_idx[lo:lo + batch], t_idx[lo:lo + batch]
                img = torch.as_tensor(data["image"][e, t], device=self.device)
                st = torch.as_tensor((data["state"][e, t] - nm["state_mean"]) / nm["state_std"], device=self.device, dtype=torch.float32)
                out = self.policy.predict_action_chunk({"observation.image": self.image_in(img), "observation.state": st})
                preds.append(out[:, 0].float().cpu().numpy() * nm["action_std"] + nm["action_mean"])
        pred = np.concatenate(preds)
        return replay_metrics(pred, data["action"][e_idx, t_idx])

    def param_counts(self) -> dict:
        p = self.policy
        total = sum(x.numel() for x in p.parameters())
        trainable = sum(x.numel() for x in p.parameters() if x.requires_grad)
        # FrozenBatchNorm2d's affine weight/bias are buffers (ours: params); count them for a like-for-like
        frozen_affine = sum(b.numel() for n, b in p.named_buffers() if n.endswith(".weight") or n.endswith(".bias"))
        by_part = {}
        for n, x in p.named_parameters():
            part = n.split(".")[1] if n.startswith("model.") else n.split(".")[0]
            by_part[part] = by_part.get(part, 0) + x.numel()
        return {"params": int(total), "params_trainable": int(trainable), "frozen_bn_affine": int(frozen_affine),
                "params_plus_frozen_bn_affine": int(total + frozen_affine), "params_by_module": by_part}


def load(args) -> tuple:
    from mjxlab.bc.act import IMAGENET_MEAN as M, IMAGENET_STD as S, Normalizer
    from mjxlab.config import load_config
    from mjxlab.tasks.arm import demos as demos_lib

    assert tuple(M) == IMAGENET_MEAN and tuple(S) == IMAGENET_STD
    overrides = list(args.overrides)
    if args.image:
        h, w = parse_image(args.image)
        overrides += [f"model.image_height={h}", f"model.image_width={w}", f"env.camera.height={h}", f"env.camera.width={w}"]
    if args.batch_size:
        overrides.append(f"train.batch_size={args.batch_size}")
    cfg = load_config(args.config, overrides)
    t0 = time.time()
    data = demos_lib.read_episodes(args.episodes, cfg.model.image_height, cfg.model.image_width, args.num_episodes or None)
    read_s = time.time() - t0
    data = {k: data[k] for k in ("image", "state", "action", "length")}
    train, held, k = split_episodes(data, args.holdout)
    n = int(train["length"].shape[0])
    nz = Normalizer.fit_episodes(train)
    norm = {k2: np.array(getattr(nz, k2)) for k2 in ("state_mean", "state_std", "action_mean", "action_std")}
    info = {"episodes": int(data["length"].shape[0]), "train_episodes": n, "holdout_episodes": k,
            "train_frames": int(train["length"].sum()), "holdout_frames": int(held["length"].sum()), "read_seconds": read_s}
    return cfg, train, held, norm, info


def provenance(device: str) -> dict:
    import torch

    from mjxlab.run import provenance as prov

    try:
        from importlib.metadata import version

        lerobot_version = version("lerobot")
    except Exception:  # noqa: BLE001
        lerobot_version = "unknown"
    dev = torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") and torch.cuda.is_available() else prov.cpu_device()
    return {"commit": prov.commit(Path(__file__).parent, fallback="uncommitted"), "date": prov.utc_date(),
            "command": prov.script_command(repo=Path(__file__).resolve().parents[2], python=Path(sys.executable).name),
            "device": f"{device}:{dev}", "torch": torch.__version__, "lerobot": lerobot_version,
            "python": platform.python_version(), "loadavg": prov.loadavg()}


def run(args) -> dict:
    cfg, train_data, held, norm, info = load(args)
    steps = args.steps or cfg.train.steps
    batch_size = cfg.train.batch_size
    print(f"[peer] {info['train_episodes']} train / {info['holdout_episodes']} held-out episodes; {steps} steps, batch {batch_size}, "
          f"{cfg.model.image_height}x{cfg.model.image_width}, device {args.device}", flush=True)
    peer = Peer(cfg, train_data, norm, args.device, args.kl, args.seed)
    counts = peer.param_counts()
    print(f"[peer] LeRobot ACT: {counts['params'] / 1e6:.2f}M parameters (+{counts['frozen_bn_affine']} frozen BN affine)", flush=True)
    result = peer.train(steps, batch_size, args.warmup, args.window)
    replay_train = {k: v[: cfg.eval.replay_episodes] for k, v in train_data.items()}
    replay = {"holdout": peer.replay(held, args.replay_batch) if info["holdout_episodes"] else None,
              "train": peer.replay(replay_train, args.replay_batch)}
    if args.device.startswith("cuda"):
        result["max_memory_gb"] = peer.torch.cuda.max_memory_allocated() / 2**30
    lr = peer.lr_cfg
    settings = {k: getattr(lr, k) for k in ("chunk_size", "n_action_steps", "dim_model", "n_heads", "dim_feedforward", "n_encoder_layers",
                                             "n_decoder_layers", "n_vae_encoder_layers", "latent_dim", "dropout", "kl_weight",
                                             "vision_backbone", "pretrained_backbone_weights", "pre_norm", "use_vae",
                                             "optimizer_lr", "optimizer_lr_backbone", "optimizer_weight_decay")}
    out = {**provenance(args.device), "impl": "lerobot ACTPolicy", "lerobot_config": settings, "optimizer": peer.optimizer_info,
           "kl_mode": args.kl, "batch_size": batch_size, "image": [cfg.model.image_height, cfg.model.image_width],
           "data": info, **counts, "train": result, "replay": replay, "not_matched": not_matched(cfg, args.kl)}
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", required=True, help="episode folders (tasks/arm/README.md format)")
    p.add_argument("--config", default="configs/act_arm.yaml")
    p.add_argument("--steps", type=int, default=0, help="optimiser steps (0: the config's train.steps)")
    p.add_argument("--batch-size", type=int, default=0, help="0: the config's train.batch_size")
    p.add_argument("--warmup", type=int, default=100, help="untimed steps first")
    p.add_argument("--window", type=int, default=100, help="steps per logged rate window")
    p.add_argument("--holdout", type=int, default=5, help="last N episodes held out for the replay error")
    p.add_argument("--num-episodes", type=int, default=0, help="read at most N episodes (0: all)")
    p.add_argument("--image", default="", help="HxW (default: the config's model.image_height x width)")
    p.add_argument("--device", default="cuda")
    p.add_argument("--kl", choices=("objective", "value"), default="objective",
                   help="objective: kl_weight / latent_dim (LeRobot sums over latent dims; same loss as ours); value: as is")
    p.add_argument("--replay-batch", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="", help="JSON path (default: print only)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    return p


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_intermixed_args(argv)
    out = run(args)
    text = json.dumps(out, indent=1, default=float)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"[peer] wrote {args.out}")
    print(f"[peer] {out['train']['steps_per_s']:.2f} steps/s, {out['params'] / 1e6:.2f}M params, replay holdout "
          f"{(out['replay']['holdout'] or out['replay']['train'])['replay_joint_error_deg']:.3f} deg", flush=True)
    return out


if __name__ == "__main__":
    main()

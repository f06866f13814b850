"""The tiny ACT arm run the arm export tests share, made without training.

`configs/act_arm_quick.yaml` pinned small by overrides (48x64 camera, ResNet width 8, d_model 32,
one layer per transformer, chunk 8), random-init by the job's own `init_learner` and
checkpointed into a run directory as `mjxlab train` leaves it, with a normaliser whose action
mean sits 10-28 deg away from home, so the untrained policy really moves the arm. Its
`episodes/` are recorded from the MJX sim HAL (the one the loopback test drives), so the export's
parity observations are real rendered frames decoded as the Pi decodes them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
QUICK = REPO / "configs" / "act_arm_quick.yaml"
HEIGHT, WIDTH = 48, 64
CHUNK = 8
OVERRIDES = [
    f"env.camera.height={HEIGHT}", f"env.camera.width={WIDTH}",
    f"model.image_height={HEIGHT}", f"model.image_width={WIDTH}", "model.backbone_width=8",
    "model.d_model=32", "model.n_heads=4", "model.cvae_layers=1", "model.fuser_layers=1", "model.decoder_layers=1",
    "model.latent_dim=8", f"model.chunk_size={CHUNK}",
]  # fmt: skip
ACTION_MEAN_DEG = [110.0, 105.0, 118.0, 100.0, 110.0]
EPISODES, FRAMES_PER_EPISODE = 2, 12
SIM_OPTIONS = [f"height={HEIGHT}", f"width={WIDTH}", "rate_hz=5", "seed=3"]


def record_episodes(arm, root: Path, episodes: int = EPISODES, frames: int = FRAMES_PER_EPISODE) -> int:
    """Drive the sim arm along a sweep from home and record each frame in the teleop format."""
    from mjxlab_deploy.arm.episodes import EpisodeWriter

    writer = EpisodeWriter(root, fps=arm.rate_hz, source="sim")
    home, target = np.full(5, 90.0), np.array(ACTION_MEAN_DEG)
    for e in range(episodes):
        arm.reset(seed=e)
        writer.begin()
        for t in range(frames):
            cmd = home + (target - home) * (t + 1) / frames
            writer.add(arm.capture_jpeg(), arm.joint_state(), cmd, t / arm.rate_hz)
            arm.set_joints(cmd)
            arm.step(1.0 / arm.rate_hz)
        writer.end()
    arm.reset(seed=0)
    arm.commands.clear()
    return episodes * frames


def make_tiny_act_run(root: Path, arm):
    """(run, cfg, recorded frames): a run directory with one checkpoint, a normaliser and episodes."""
    from mjxlab import config as config_lib
    from mjxlab.bc.act import ACT
    from mjxlab.run.checkpoint import Checkpointer
    from mjxlab.run.rundir import RunDir
    from mjxlab.tasks.arm import job

    cfg = config_lib.load_config(QUICK, OVERRIDES)
    run = RunDir.create(root, "tiny_act", cfg)
    learner = job.init_learner(cfg, ACT(cfg.model), job.make_optimizer(cfg.train))
    ckpt = Checkpointer(run.checkpoints)
    try:
        ckpt.save(0, learner, {"reason": "test", "config_hash": config_lib.config_hash(cfg)})
    finally:
        ckpt.close()
    norm = {"state_mean": [90.0] * 5, "state_std": [10.0] * 5, "action_mean": ACTION_MEAN_DEG, "action_std": [4.0] * 5}
    (run.path / "normalizer.json").write_text(json.dumps(norm))
    frames = record_episodes(arm, run.path / "episodes")
    return run, cfg, frames

"""``mjxlab-eyebot``: drive an exported lane policy on the EyeBot (or its simulator).

The command line (``mjxlab-eyebot`` and ``python -m mjxlab_deploy.eyebot.runner``): flags ->
the HAL (RoBIOS, ``--hal fake``, ``--sim TRACK_FILE``) and a ``RunConfig``, then ``execute``.
The control loop is ``eyebot/loop.py``, what it records ``eyebot/telemetry.py``, signals and
exit codes ``eyebot/shutdown.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Sequence

from mjxlab_deploy.eyebot.loop import (
    DEFAULT_EPISODES,
    DEFAULT_FRONT_THRESHOLD_MM,
    PROG,
    RunConfig,
    discover_models,
    log,
    stop_motors,
)
from mjxlab_deploy.eyebot.shutdown import EXIT_CONTRACT, execute
from mjxlab_deploy.hal import Platform
from mjxlab_deploy.lane_policy import EVAL, MODES
from mjxlab_deploy.lanesim.rules import EVAL_MAX_STEPS
from mjxlab_deploy.sim_options import SIM_OPTION_FLAG, parse_sim_options


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog=PROG, description="Run an mjxlab lane policy (ONNX) on an EyeBot.")
    ap.add_argument("--onnx", default=None, help="model file or folder (default: *.onnx here)")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--hal", choices=("robios", "fake"), default="robios",
                     help="robios: the real 'eye' module; fake: synthetic camera, wall clock")
    src.add_argument("--sim", metavar="TRACK_FILE", default=None,
                     help="closed loop in the lane simulator (sim time)")
    ap.add_argument("--sim-seed", type=int, default=0, help="simulator noise seed")
    ap.add_argument(SIM_OPTION_FLAG, dest="sim_option", action="append", default=[], metavar="KEY=VALUE",
                    help="simulator setting (noise, latency), repeatable; VALUE is JSON if it parses, else text")
    # hidden alias: the EyeBot's own spelling before both CLIs shared one, so old commands still run
    ap.add_argument("--sim-opt", dest="sim_option", action="append", help=argparse.SUPPRESS)
    ap.add_argument("--first-spawn", type=int, default=0, help="sim: spawn of the first episode")
    ap.add_argument("--mode", choices=MODES, default=None,
                    help="skip the LCD menu and run this mode (default in --sim / --hal fake: eval)")
    ap.add_argument("--episodes", type=int, default=None,
                    help=f"episodes per mode start (default: one per spawn in --sim, else {DEFAULT_EPISODES})")
    ap.add_argument("--max-steps", type=int, default=EVAL_MAX_STEPS, help="step budget per episode")
    ap.add_argument("--front-threshold-mm", type=int, default=DEFAULT_FRONT_THRESHOLD_MM,
                    help="stop while the front PSD reads nearer than this (0: off)")
    ap.add_argument("--limit-deg", type=float, default=None, help="override metadata steering_limit_deg")
    ap.add_argument("--speed", type=float, default=None, help="override metadata forward_speed_mm_s")
    ap.add_argument("--period-ms", type=float, default=None, help="override metadata control_period_ms")
    ap.add_argument("--seed", type=int, default=None, help="train-mode exploration noise seed")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    ap.add_argument("--telemetry", type=Path, default=None, help="per-frame CSV path")
    ap.add_argument("--summary", type=Path, default=None, help="episode summary JSON path")
    ap.add_argument("--no-lcd-frames", action="store_true", help="do not show camera frames on the LCD")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority for a low-jitter loop (needs root; 0: off)")
    return ap.parse_args(argv)


def set_realtime(priority: int) -> str:
    """Ask for SCHED_FIFO so wake-ups are not delayed by other load (needs root or CAP_SYS_NICE).

    On a loaded 2-core x86 this took the loop's p99 jitter from ~3 ms to ~0.01 ms. The loop
    sleeps most of each period, so a real-time priority does not starve the system.
    """
    if priority <= 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (AttributeError, OSError) as err:
        return f"normal scheduling (SCHED_FIFO {priority} refused: {err})"


def build_platform(args: argparse.Namespace) -> Platform:
    """The HAL the flags ask for (imported late: the robot has no simulator, and vice versa)."""
    if args.sim is not None:
        from mjxlab_deploy.hal.sim_eye import load_sim

        return load_sim(args.sim, seed=args.sim_seed, first_spawn=args.first_spawn, **parse_sim_options(args.sim_option))
    if args.hal == "fake":
        from mjxlab_deploy.hal.fake_eye import make_fake_platform

        return make_fake_platform()
    from mjxlab_deploy.hal import load_robios

    return load_robios()


def config_from_args(args: argparse.Namespace, platform: Platform) -> RunConfig:
    """CLI flags -> RunConfig; the simulator's spawn count sets the default episode budget."""
    models, index = discover_models(args.onnx)
    mode = args.mode if args.mode is not None or platform.name == "robios" else EVAL
    episodes = args.episodes
    if episodes is None:
        episodes = getattr(platform.episodes, "default_episodes", DEFAULT_EPISODES)
    return RunConfig(
        models=tuple(models),
        model_index=index,
        mode=mode,
        episodes=int(episodes),
        max_steps=args.max_steps,
        front_threshold_mm=args.front_threshold_mm,
        limit_deg=args.limit_deg,
        speed_mm_s=args.speed,
        period_ms=args.period_ms,
        seed=args.seed,
        threads=args.threads,
        telemetry=args.telemetry,
        summary=args.summary,
        show_frames=not args.no_lcd_frames,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``mjxlab-eyebot``; returns the process exit code."""
    args = parse_args(argv)
    try:
        platform = build_platform(args)
    except Exception as err:
        log(f"cannot start the HAL: {type(err).__name__}: {err}")
        return EXIT_CONTRACT
    try:
        config = config_from_args(args, platform)
    except (FileNotFoundError, ValueError) as err:
        stop_motors(platform.eye)
        log(f"{err}. Motors stopped.")
        return EXIT_CONTRACT
    if args.rt_priority:
        log(set_realtime(args.rt_priority))
    return execute(config, platform)


if __name__ == "__main__":
    sys.exit(main())

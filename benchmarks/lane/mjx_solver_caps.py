"""Does the MJX robot still drive as commanded when its constraint solver is capped?

    python benchmarks/lane/mjx_solver_caps.py --caps 100/50 8/8 4/4 2/4 --robots 256

For each `iterations/ls_iterations` cap (env.solver_iterations / env.solver_ls_iterations) a batch
of robots drives straight at 150 mm/s for 1 s, then turns at a commanded 30 deg/s for 1 s and at
full lock (90 deg/s) for 1 s; the speed and turn rates over the second half of each part are
compared with the commands, and one control step of the batch (20 physics substeps) is timed. A
cap is only worth its speed if the robot still drives like the uncapped one. Writes benchmarks/results/lane_mjx_solver_caps_<device>.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.run import provenance
from mjxlab.tasks.lane_keeping.robot import MJXRobot
from mjxlab_deploy.lanesim.kinematics import WHEEL_BASE_MM

REPO = Path(__file__).resolve().parents[2]
SPEED_MM_S = 150.0
TURN_DEG_S = (30.0, 90.0)  # a gentle turn and the steering's full lock


def drive(iterations: int, ls_iterations: int, robots: int, friction: float = 0.9) -> dict:
    robot = MJXRobot(0.1, iterations=iterations, ls_iterations=ls_iterations)
    fr = jnp.full((robots,), friction)
    init = jax.jit(jax.vmap(lambda f: robot.init(0.0, 0.0, 0.0, f)))
    step = jax.jit(jax.vmap(robot.step))
    pose = jax.jit(jax.vmap(robot.pose))
    straight = (jnp.full((robots,), SPEED_MM_S),) * 2
    turns = []
    for deg_s in TURN_DEG_S:
        dv = np.radians(deg_s) * WHEEL_BASE_MM / 2
        turns.append((jnp.full((robots,), SPEED_MM_S - dv), jnp.full((robots,), SPEED_MM_S + dv)))

    t0 = time.time()
    data = jax.block_until_ready(step(init(fr), *straight, fr))
    compile_s = time.time() - t0
    t0 = time.time()
    for _ in range(5):
        data = step(data, *straight, fr)
    jax.block_until_ready(data)
    step_ms = (time.time() - t0) / 5 * 1000

    data, marks = init(fr), []
    for wheels in (straight, *turns):
        for k in range(10):  # 1 s at 10 Hz; measured over its second half
            if k == 5:
                marks.append(np.asarray(pose(data)))
            data = step(data, *wheels, fr)
        marks.append(np.asarray(pose(data)))
    (x0, y0, _), (x1, y1, _) = marks[:2]
    speed = np.hypot(x1 - x0, y1 - y0) / 0.5
    turn_rates = {}
    for deg_s, (start, end) in zip(TURN_DEG_S, zip(marks[2::2], marks[3::2])):
        rate = np.degrees(np.angle(np.exp(1j * (end[2] - start[2])))) / 0.5  # yaw change wrapped to +-180 deg
        turn_rates[f"{deg_s:g}"] = {"median": float(np.median(rate)), "range": [float(rate.min()), float(rate.max())]}
    return {"iterations": iterations, "ls_iterations": ls_iterations, "robots": robots, "compile_s": round(compile_s, 2),
            "control_step_ms": round(step_ms, 2), "speed_mm_s_median": float(np.median(speed)), "speed_mm_s_range": [float(speed.min()), float(speed.max())],
            "turn_deg_s_by_commanded": turn_rates}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--caps", nargs="+", default=["100/50", "8/8", "4/4"], help="iterations/ls_iterations pairs")
    ap.add_argument("--robots", type=int, default=256)
    ap.add_argument("--out", type=Path, help="default: benchmarks/results/lane_mjx_solver_caps_<backend>.json")
    args = ap.parse_args(argv)
    device = provenance.backend_device()
    record = {**provenance.record_header(sys.argv if argv is None else ["benchmarks/lane/mjx_solver_caps.py", *argv], REPO, device),
              "benchmark": "lane_mjx_solver_caps", "jax": jax.__version__, "commanded": {"speed_mm_s": SPEED_MM_S, "turn_deg_s": list(TURN_DEG_S)},
              "results": []}
    out = args.out or provenance.results_dir(REPO / "benchmarks" / "results") / f"lane_mjx_solver_caps_{jax.default_backend()}.json"
    for cap in args.caps:
        iterations, ls_iterations = (int(v) for v in cap.split("/"))
        row = drive(iterations, ls_iterations, args.robots)
        record["results"].append(row)
        print(json.dumps(row), flush=True)
        provenance.write_record(record, out)  # after every cap: a cut run keeps what it measured
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

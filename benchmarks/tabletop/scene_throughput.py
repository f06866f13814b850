"""Labelled tabletop scenes per second: sample + MJX settle + contacts/support + three 128x128
RGB-D-segmentation cameras (the analytic ray-cast renderer), batched under one jit.

    python benchmarks/tabletop/scene_throughput.py [--batch 4096] [--size 128] [--settle 60] [--profile] [--solvers 100/50 8/8]
        [--part all|settle|render]

`--solvers`: MJX solver caps (iterations/line-search iterations) of the settle steps, one row each;
8/8 and 4/4 settle to the same positions and support relation (benchmarks/results/tabletop_solver_caps_cpu.json).
`--part settle` / `--part render` times one half alone (render: the three cameras on the sampled,
unsettled objects). Each row has the compiled program's scratch memory per scene (XLA's memory
analysis), which says how large a batch fits before one is tried.

Goal (issue 4): >= 10,000 labelled scenes/s on one H100.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).parent))
from _record import profile, save  # noqa: E402

from mjxlab.tasks.tabletop import render, scenes  # noqa: E402


def part_of_labeller(part: str, cfg: scenes.SceneConfig, size: int):
    """key -> the work of `part`: the whole labelled scene, its settle, or its three cameras."""
    if part == "all":
        return scenes.make_labeller(cfg, size, size)
    if part == "settle":
        settle = scenes.make_settle(cfg)
        return lambda key: settle(scenes.sample_objects(key, cfg))
    cams = [render.named_camera(n, size, size) for n in render.NAMED_CAMERAS]
    return lambda key: scenes.render_views(scenes.sample_objects(key, cfg), cams)


def time_batch(part: str, cfg: scenes.SceneConfig, size: int, batch: int, repeats: int):
    """(row, compiled program): compile, scratch memory per scene, the best of `repeats` batches."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    t0 = time.perf_counter()
    label = jax.jit(jax.vmap(part_of_labeller(part, cfg, size))).lower(keys).compile()
    memory = label.memory_analysis()
    jax.block_until_ready(label(keys))
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        keys = jax.random.split(jax.random.PRNGKey(r + 1), batch)
        t0 = time.perf_counter(); jax.block_until_ready(label(keys)); times.append(time.perf_counter() - t0)
    best = min(times)
    return {"batch": batch, "compile_s": compile_s, "batch_s": best, "scenes_per_s": batch / best,
            "scratch_mb_per_scene": memory.temp_size_in_bytes / batch / 1e6 if memory else None,
            "output_mb_per_scene": memory.output_size_in_bytes / batch / 1e6 if memory else None}, label


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[4096], help="scenes per batch, one row each (an out-of-memory batch is a row that says so)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--settle", type=int, default=60)
    ap.add_argument("--max-objects", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="trace one more batch of the last row that ran (jax.profiler): where its time goes")
    ap.add_argument("--solvers", nargs="+", default=["100/50"], help="iterations/ls_iterations caps of the settle's MJX solver")
    ap.add_argument("--part", choices=("all", "settle", "render"), default="all", help="time the whole labeller or one half of it")
    a = ap.parse_args(argv)
    figures = {"image_size": a.size, "cameras": 3, "settle_steps": a.settle, "max_objects": a.max_objects,
               "part": a.part, "goal_scenes_per_s": 10000, "rows": []}
    last = None
    for batch in a.batch:
        for solver in a.solvers:
            iterations, ls_iterations = (int(v) for v in solver.split("/"))
            cfg = scenes.SceneConfig(max_objects=a.max_objects, settle_steps=a.settle, solver_iterations=iterations, solver_ls_iterations=ls_iterations)
            try:
                row, label = time_batch(a.part, cfg, a.size, batch, a.repeats)
                last = (label, batch)
            except jax.errors.JaxRuntimeError as e:  # out of device memory: say so, try the next row
                row = {"batch": batch, "error": str(e).splitlines()[0][:300]}
            figures["rows"].append({"solver": solver, **row})
            save("tabletop_scene_throughput", figures)  # after every row: a cut run keeps what it measured
    if a.profile and last is not None:
        label, batch = last
        keys = jax.random.split(jax.random.PRNGKey(a.repeats + 1), batch)
        save("tabletop_scene_throughput", {**figures, "profile": profile(lambda: jax.block_until_ready(label(keys)))})


if __name__ == "__main__":
    main()

"""Lane-keeping benchmarks: env throughput and end-to-end PPO training throughput.

    mjxlab bench lane_env [--envs 1024,4096,16384] [--backend mjx] [--courses 1,64] [key=value ...] [--out FILE]
    mjxlab bench lane_ppo [CONFIG] [key=value ...] [--out FILE]

Each writes a JSON record with the device, date, commit and command beside its figures.
`--courses 1,64` measures the env on 1 course (`env.track`) and on N generated ones (`env.tracks`:
course_gen seeds 0..N-1, each env drawing its course at reset), with the device memory their
stacked textures, boxes and spawns take; `key=value` items override the env config (e.g.
`camera.width=80 camera.height=60 texel_mm=10` for the quick preset's env).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp

from mjxlab.run import provenance


def record_header(argv: list[str]) -> dict:
    return {
        "device": provenance.jax_device(),
        "device_count": jax.device_count(),
        "date": provenance.local_date(),
        "commit": provenance.commit(),
        "command": "mjxlab bench " + " ".join(argv),
        "jax": jax.__version__,
    }


def env_throughput(num_envs: int, backend: str, steps: int = 100, randomization: bool = True, courses: int = 1,
                   overrides: tuple[str, ...] = ()) -> dict:
    from mjxlab import config as config_lib
    from mjxlab.envs import wrap_for_training
    from mjxlab_deploy.lanesim.world import full_randomization

    from .courses import CourseGenerator, TrackSet
    from .env import LaneEnvConfig, LaneKeepingEnv

    cfg = config_lib.build(LaneEnvConfig, {"backend": backend}, list(overrides))
    cfg = replace(cfg, randomization=full_randomization() if randomization else LaneEnvConfig().randomization)
    if courses > 1:
        cfg = replace(cfg, tracks=TrackSet(generate=CourseGenerator(count=courses)))
    t = time.time()
    base = LaneKeepingEnv(cfg)
    build_s = time.time() - t
    env = wrap_for_training(base)

    def run(state, rng):
        def body(carry, _):
            s, r = carry
            r, k = jax.random.split(r)
            a = jax.random.uniform(k, (num_envs, 1), minval=-1, maxval=1)
            s = env.step(s, a)
            return (s, r), s.obs[:, 0, 0, 0].mean()

        return jax.lax.scan(body, (state, rng), None, steps)

    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), num_envs))
    fn = jax.jit(run)
    t = time.time()
    out = fn(state, jax.random.PRNGKey(1))
    jax.block_until_ready(out)
    compile_s = time.time() - t
    times = []
    for i in range(3):
        t = time.time()
        out = fn(out[0][0], jax.random.PRNGKey(2 + i))
        jax.block_until_ready(out)
        times.append(time.time() - t)
    best = min(times)
    course_bytes = base.stack.device_bytes() if base.num_courses > 1 else base.world.camera.tex_data.nbytes
    return {"num_envs": num_envs, "backend": backend, "randomization": randomization, "steps": steps, "courses": base.num_courses,
            "env_overrides": list(overrides), "build_s": build_s, "course_arrays_mb": course_bytes / 2**20,
            "process_peak_rss_mb": peak_rss_mb(), "compile_s": compile_s, "seconds": best, "env_steps_per_s": num_envs * steps / best}


def peak_rss_mb() -> float:
    """This process's peak resident memory (host RAM; on CPU also the device's), MiB."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def ppo_throughput(cfg, chunks: int = 3) -> dict:
    from mjxlab.run import loop as loop_lib

    from . import job

    env, ppo = job.build_ppo(cfg)
    programs = loop_lib.build_programs(ppo, cfg.loop.num_seeds, cfg.loop.devices)  # the training loop's own (sharded) programs
    with jax.set_mesh(programs.mesh):
        t = time.time()
        state = programs.init(loop_lib.seed_keys(0, cfg.loop.num_seeds))
        state, m = programs.chunk(state)
        jax.block_until_ready(m)
        compile_s = time.time() - t
        cost = chunk_cost(programs.chunk, state)
        t = time.time()
        for _ in range(chunks):
            state, m = programs.chunk(state)
        jax.block_until_ready(m)
        dt = time.time() - t
    steps = chunks * ppo.updates_per_chunk * ppo.steps_per_update * cfg.loop.num_seeds
    return {"compile_s": compile_s, "seconds": dt, "env_steps": steps, "env_steps_per_s": steps / dt,
            "num_envs": cfg.ppo.num_envs, "num_seeds": cfg.loop.num_seeds, "epochs_mean": float(jnp.mean(m["ppo/epochs"])),
            "devices": int(programs.mesh.devices.size), "mesh": {k: int(v) for k, v in programs.mesh.shape.items()},
            "minibatch_split": cfg.ppo.minibatch_split,
            # XLA's own count for one chunk (K updates incl. their rollouts): the ceiling's inputs
            "chunk_flops": cost.get("flops"), "chunk_bytes_accessed": cost.get("bytes accessed"),
            "achieved_tflops": (cost.get("flops") or 0.0) * chunks / dt / 1e12}


def chunk_cost(chunk_fn, state) -> dict:
    """FLOPs and bytes of one compiled chunk as XLA counts them ({} where the backend cannot)."""
    try:
        cost = chunk_fn.lower(state).compile().cost_analysis()
    except Exception:  # noqa: BLE001 - an optional figure; some backends do not implement it
        return {}
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {k: float(v) for k, v in (cost or {}).items() if k in ("flops", "bytes accessed")}


def side_by_side(cfg) -> dict:
    """Our PPO and brax's PPO on the same env, network, batch geometry and step budget."""
    import tempfile

    import numpy as np

    from mjxlab.run.rundir import RunDir

    from . import brax_peer, job
    from . import evaluate as eval_lib

    run = RunDir.create(tempfile.mkdtemp(), "side_by_side", cfg)
    t = time.time()
    summary = job.train(replace(cfg, export=replace(cfg.export, on_finish=False)), run)
    rows = [r for r in run.read_metrics() if r.get("wall_clock_s", 0.0) > 0.0]  # chunk rows, the first after the compile
    ours = {"wall_clock_s": time.time() - t, "train_wall_clock_s": summary["train_wall_clock_s"],
            "env_steps_per_s": summary["env_steps"] / summary["train_wall_clock_s"],
            "steady_env_steps_per_s": (rows[-1]["env_steps"] - rows[0]["env_steps"]) / max(rows[-1]["wall_clock_s"] - rows[0]["wall_clock_s"], 1e-9)
            if len(rows) >= 2 else float("nan"),
            "progress_median": summary["final_eval"]["progress_median"], "lap_completion_rate": summary["final_eval"]["lap_completion_rate"]}
    peer = brax_peer.train_brax(cfg, cfg.ppo.total_env_steps, num_evals=3)
    env, _, _ = job.make_evaluator(cfg, cfg.eval.seeds)
    policy_net = peer["net_cls"](2)

    def policy(params, obs):  # brax's tanh-Normal: the first half of its outputs is the mean
        return jnp.tanh(policy_net.apply(params, obs)[:, :1])

    rollout = eval_lib.make_rollout(env, policy, cfg.eval.seeds, cfg.eval.max_steps, cfg.eval.trajectory_stride)
    episodes = jax.device_get(jax.jit(rollout)(peer["params"][1], jax.random.PRNGKey(12345)))
    brax_eval = eval_lib.summarize(episodes, env.world)
    theirs = {"wall_clock_s": peer["wall_clock_s"], "env_steps_per_s": peer["env_steps_per_s"], "steady_env_steps_per_s": peer["steady_env_steps_per_s"],
              "progress_median": brax_eval["progress_median"], "lap_completion_rate": brax_eval["lap_completion_rate"]}
    return {"mjxlab": ours, "brax": theirs, "throughput_ratio": ours["env_steps_per_s"] / max(theirs["env_steps_per_s"], 1e-9),
            "steady_throughput_ratio": ours["steady_env_steps_per_s"] / max(theirs["steady_env_steps_per_s"], 1e-9),
            "env_steps": summary["env_steps"],
            "note": "brax trains at a fixed 90 deg/s limit (no schedule). env_steps_per_s: env steps / the whole training wall-clock incl. "
                    "compiles and evals, both sides; steady_env_steps_per_s: after the first compiled chunk (ours: first to last chunk row "
                    "of metrics.jsonl) or training epoch (brax: 2nd to last progress call), with the evals that fall inside (brax: one per progress call; ours: every loop.eval_every_chunks)",
            "progress_values": np.asarray(episodes["progress"]).tolist()}


def main(argv: list[str]) -> int:
    name, rest = argv[0], argv[1:]
    ap = argparse.ArgumentParser(prog=f"mjxlab bench {name}")
    ap.add_argument("--out", type=Path)
    if name == "lane_env":
        ap.add_argument("--envs", default="1024,4096,16384")
        ap.add_argument("--backend", default="mjx")
        ap.add_argument("--steps", type=int, default=100)
        ap.add_argument("--no-randomization", action="store_true")
        ap.add_argument("--courses", default="1", help="course counts to compare, e.g. 1,64 (N > 1: generated seeds 0..N-1)")
        ap.add_argument("items", nargs="*", help="env config overrides key=value (e.g. texel_mm=10)")
        args = ap.parse_args(rest)
        record = {**record_header(argv), "benchmark": "lane_env", "load_average_start": provenance.loadavg(), "results": []}
        for count in args.courses.split(","):
            for n in args.envs.split(","):
                r = env_throughput(int(n), args.backend, args.steps, not args.no_randomization, int(count), tuple(args.items))
                print(f"{r['num_envs']:>6} envs {r['courses']:>3} course(s) {r['env_steps_per_s']:>12,.0f} env-steps/s  "
                      f"(course arrays {r['course_arrays_mb']:.0f} MiB, peak RSS {r['process_peak_rss_mb']:.0f} MiB, "
                      f"build {r['build_s']:.0f} s, compile {r['compile_s']:.0f} s)", flush=True)
                record["results"].append(r)
                record["load_average_end"] = provenance.loadavg()
                if args.out:  # written after each size, so a run cut short keeps what it measured
                    args.out.parent.mkdir(parents=True, exist_ok=True)
                    args.out.write_text(json.dumps(record, indent=1))
    elif name == "lane_ppo":
        from mjxlab import config as config_lib

        ap.add_argument("items", nargs="*")
        ap.add_argument("--chunks", type=int, default=3)
        args = ap.parse_args(rest)
        path = next((i for i in args.items if "=" not in i), "configs/lane_keeping.yaml")
        cfg = config_lib.load_config(path, [i for i in args.items if "=" in i])
        result = ppo_throughput(cfg, args.chunks)
        print(f"PPO: {result['env_steps_per_s']:,.0f} env-steps/s ({result['num_seeds']} seed(s), {result['devices']} device(s), "
              f"mesh {result['mesh']}, compile {result['compile_s']:.0f} s)")
        record = {**record_header(argv), "benchmark": "lane_ppo", "config": config_lib.to_dict(cfg), "results": result}
    elif name == "lane_brax":
        from mjxlab import config as config_lib

        ap.add_argument("items", nargs="*")
        args = ap.parse_args(rest)
        path = next((i for i in args.items if "=" not in i), "configs/lane_keeping.yaml")
        cfg = config_lib.load_config(path, [i for i in args.items if "=" in i])
        record = {**record_header(argv), "benchmark": "lane_brax", "config": config_lib.to_dict(cfg), "results": side_by_side(cfg)}
        r = record["results"]
        print(f"mjxlab PPO {r['mjxlab']['env_steps_per_s']:,.0f} env-steps/s, brax PPO {r['brax']['env_steps_per_s']:,.0f}: "
              f"ratio {r['throughput_ratio']:.2f} (steady {r['mjxlab']['steady_env_steps_per_s']:,.0f} vs "
              f"{r['brax']['steady_env_steps_per_s']:,.0f}: {r['steady_throughput_ratio']:.2f}); final progress {r['mjxlab']['progress_median']:.2f} vs {r['brax']['progress_median']:.2f}")
    else:
        raise SystemExit(f"unknown lane benchmark {name!r}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


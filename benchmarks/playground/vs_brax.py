"""mjxlab PPO vs brax PPO on MuJoCo Playground envs: the same env object, hyperparameters, network
sizes and step budget, in one run; eval episode reward against env steps and wall-clock.

    python benchmarks/playground/vs_brax.py --config configs/playground_cartpole_balance.yaml \
        --config configs/playground_pendulum_swingup.yaml --seeds 3 --steps 1000000 --evals 6

Overrides after the options apply to every config (`ppo.num_envs=2048 ppo.num_epochs=16`: the GPU stage).

Both sides: `ppo.num_envs` envs, `ppo.unrolls_per_update` unrolls of `ppo.unroll_length` steps per
update (brax: `mjxlab.rl.ppo.brax_batch_size`), `ppo.num_epochs` epochs of `ppo.num_minibatches`
minibatches, the config's lr / entropy / discount / reward scaling / observation normalisation,
brax's network (policy 4x32, value 5x256, swish). What still differs is listed under `not_matched`.
Our seeds run one after another here too (not vmapped), so throughput compares trainer with trainer.
Writes benchmarks/results/playground_vs_brax[_NAME].json and a PNG of both curves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
NOT_MATCHED = [
    "advantages: brax recomputes GAE in every minibatch with the current value net and uses its TD(lambda)-return "
    "form; mjxlab computes standard GAE once per update",
    "initial policy: brax's scale is softplus of a randomly initialised layer (about 0.69 on average) and its mean "
    "random; mjxlab starts every state at scale 0.694 and mean ~0",
    "brax evaluates with its Evaluator (num_eval_envs episodes); mjxlab with eval.periodic_episodes episodes: "
    "both the deterministic policy's return until the episode ends",
]


def ours(cfg, evals: int) -> dict:
    from mjxlab.rl import ppo
    from mjxlab.run.rundir import RunDir
    from mjxlab.tasks.ppo import job

    updates = ppo.num_updates(cfg.ppo)
    chunks = max(1, updates // cfg.ppo.updates_per_chunk)
    cfg = replace(cfg, loop=replace(cfg.loop, eval_every_chunks=max(1, chunks // evals), progress_bar=False,
                                    checkpoint_every_chunks=10**6))
    run = RunDir.create(tempfile.mkdtemp(), "ours", cfg)
    t0 = time.time()
    summary = job.train(cfg, run)
    rows = [r for r in run.read_metrics() if r.get("eval/episode_reward") is not None]
    curve = [{"env_steps": int(r["env_steps"]), "wall_clock_s": float(r["wall_clock_s"]),
              "episode_reward": float(r["eval/episode_reward"])} for r in rows]
    (a, b) = curve[1], curve[-1]  # as for brax: between the first evaluation after training began and the last
    return {"curve": curve, "final_reward": float(summary["final_eval"]["eval/episode_reward"]), "wall_clock_s": time.time() - t0,
            "train_wall_clock_s": float(summary["train_wall_clock_s"]),
            "env_steps_per_s": (b["env_steps"] - a["env_steps"]) / max(b["wall_clock_s"] - a["wall_clock_s"], 1e-9)}


def theirs(cfg, evals: int, seed: int) -> dict:
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo
    from mujoco_playground import wrapper

    from mjxlab.envs import sources
    from mjxlab.rl import ppo
    from mjxlab.tasks.lane_keeping.brax_peer import _shim_device_put_replicated

    _shim_device_put_replicated()
    p, net = cfg.ppo, cfg.network
    curve: list[dict] = []
    t0 = time.time()

    def progress(step, metrics):
        curve.append({"env_steps": int(step), "wall_clock_s": time.time() - t0,
                      "episode_reward": float(metrics["eval/episode_reward"])})

    factory = lambda obs_size, act_size, preprocess_observations_fn: ppo_networks.make_ppo_networks(  # noqa: E731
        obs_size, act_size, preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=tuple(net.hidden), value_hidden_layer_sizes=tuple(net.value_hidden))
    brax_ppo.train(
        environment=sources.make_base_env(cfg.env), wrap_env_fn=wrapper.wrap_for_brax_training,
        num_timesteps=p.total_env_steps, episode_length=cfg.env.episode_length, action_repeat=cfg.env.action_repeat,
        num_envs=p.num_envs, batch_size=ppo.brax_batch_size(p), num_minibatches=p.num_minibatches,
        unroll_length=p.unroll_length, num_updates_per_batch=p.num_epochs, learning_rate=p.learning_rate,
        entropy_cost=p.entropy_coef, discounting=p.gamma, gae_lambda=p.gae_lambda, clipping_epsilon=p.clip_eps,
        reward_scaling=p.reward_scale, normalize_observations=p.normalize_observations, normalize_advantage=True,
        network_factory=factory, num_evals=evals + 1, num_eval_envs=cfg.eval.periodic_episodes, seed=seed,
        progress_fn=progress)
    wall = time.time() - t0
    # throughput between the first and last evaluation: excludes brax's compilation before the first
    (a, b) = curve[1], curve[-1]
    return {"curve": curve, "final_reward": curve[-1]["episode_reward"], "wall_clock_s": wall,
            "env_steps_per_s": (b["env_steps"] - a["env_steps"]) / max(b["wall_clock_s"] - a["wall_clock_s"], 1e-9)}


def plot(results: dict, path: Path) -> None:
    from mjxlab.run.plots import subplots

    fig, axes = subplots(len(results), 2, figsize=(11, 3.6 * len(results)), squeeze=False)
    for row, (env_name, sides) in enumerate(results.items()):
        for side, colour in (("mjxlab", "tab:blue"), ("brax", "tab:orange")):
            for i, run in enumerate(sides[side]):
                c = run["curve"]
                label = side if i == 0 else None
                axes[row, 0].plot([p["env_steps"] for p in c], [p["episode_reward"] for p in c], "o-", ms=3, color=colour, alpha=0.7, label=label)
                axes[row, 1].plot([p["wall_clock_s"] for p in c], [p["episode_reward"] for p in c], "o-", ms=3, color=colour, alpha=0.7, label=label)
        axes[row, 0].set(title=f"{env_name}: eval episode reward", xlabel="env steps", ylabel="episode reward")
        axes[row, 1].set(title=f"{env_name}: against wall-clock", xlabel="seconds (incl. compilation)")
        axes[row, 0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", action="append", required=True)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=0, help="env steps per run (0: the config's ppo.total_env_steps)")
    ap.add_argument("--evals", type=int, default=6)
    ap.add_argument("--name", default="")
    ap.add_argument("items", nargs="*", help="config overrides key=value for every --config (e.g. ppo.num_envs=2048)")
    ap.add_argument("--out", type=Path, default=Path(os.environ.get("MJXLAB_RESULTS", REPO / "benchmarks" / "results")))
    args = ap.parse_args(argv)

    import jax

    from mjxlab import config as config_lib
    from mjxlab.envs import sources
    from mjxlab.run import provenance

    stem = "playground_vs_brax" + (f"_{args.name}" if args.name else "")
    record = {"benchmark": "playground_vs_brax", "command": provenance.script_command(repo=REPO), "device": provenance.jax_device(),
              "date": provenance.local_date(), "commit": provenance.commit(REPO, dirty=True), "jax": jax.__version__,
              "load_average_start": os.getloadavg(), "not_matched": NOT_MATCHED, "results": {}, "configs": {}}
    args.out.mkdir(parents=True, exist_ok=True)
    for path in args.config:
        overrides = list(args.items) + ([f"ppo.total_env_steps={args.steps}"] if args.steps else [])
        cfg = config_lib.load_config(path, overrides)
        name = sources.source_name(cfg.env)
        record["configs"][name] = config_lib.to_dict(cfg)
        sides = record["results"].setdefault(name, {"mjxlab": [], "brax": []})
        for seed in range(args.seeds):
            seeded = replace(cfg, loop=replace(cfg.loop, seed=seed))
            for side, fn in (("mjxlab", lambda: ours(seeded, args.evals)), ("brax", lambda: theirs(seeded, args.evals, seed))):
                out = fn()
                sides[side].append(out)
                print(f"{name} seed {seed} {side}: final reward {out['final_reward']:.1f}, {out['env_steps_per_s']:,.0f} env-steps/s", flush=True)
                (args.out / f"{stem}.json").write_text(json.dumps(record, indent=1))  # after every run: a cut run keeps what it measured
        ours_final = np.median([r["final_reward"] for r in sides["mjxlab"]])
        brax_final = np.median([r["final_reward"] for r in sides["brax"]])
        sides["summary"] = {
            "final_reward_median": {"mjxlab": float(ours_final), "brax": float(brax_final)},
            "reaches_brax_within_5pct": bool(ours_final >= brax_final - 0.05 * abs(brax_final)),
            "env_steps_per_s_median": {s: float(np.median([r["env_steps_per_s"] for r in sides[s]])) for s in ("mjxlab", "brax")},
        }
        print(f"{name}: {json.dumps(sides['summary'])}", flush=True)
    record["load_average_end"] = os.getloadavg()
    (args.out / f"{stem}.json").write_text(json.dumps(record, indent=1))
    plot({k: v for k, v in record["results"].items()}, args.out / f"{stem}.png")
    print(f"written: {args.out / (stem + '.json')}, {args.out / (stem + '.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

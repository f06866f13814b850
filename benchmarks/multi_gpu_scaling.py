"""Multi-GPU scaling of lane-keeping PPO training (issue 5), on one machine in one call.

Env-steps/s of the training loop's own sharded programs (`mjxlab bench lane_ppo`) at 1, 2, 4, 8
GPUs with the global batch scaled (`--envs-per-device` envs per GPU, so each GPU keeps the
single-GPU batch), for both minibatch splits; scaling efficiency = (steps/s at N) / (N x steps/s
at 1), all measured here. Then a 2N-seed sweep on N GPUs (seeds spread over the devices). Each
point is its own process that sees only its GPUs (CUDA_VISIBLE_DEVICES), with a time limit.

    python benchmarks/multi_gpu_scaling.py --out benchmarks/results/multi_gpu_scaling.json
    python benchmarks/multi_gpu_scaling.py --counts 1,2 --splits per_env        # an x2 machine
    # smoke test on CPU (4 host devices, tiny config; figures meaningless):
    python benchmarks/multi_gpu_scaling.py --cpu-devices 4 --counts 1,2 --splits per_env \\
        --config tests/configs/tiny.yaml --envs-per-device 8 --chunks 1 --sweep-seeds-per-device 1

Goal (issue 5): >= 90% scaling efficiency at 2 GPUs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mjxlab.run import provenance

REPO = Path(__file__).resolve().parents[1]


def device_count(cpu_devices: int) -> int:
    if cpu_devices:
        return cpu_devices
    out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, check=False).stdout
    return sum(1 for line in out.splitlines() if line.startswith("GPU "))


def bench(config: str, overrides: list[str], chunks: int, visible: int, cpu_devices: int, timeout_s: int) -> dict:
    """One `mjxlab bench lane_ppo` point in a fresh process; its JSON record (or the failure)."""
    env = dict(os.environ)
    if cpu_devices:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={cpu_devices}"
        env["JAX_PLATFORMS"] = "cpu"
    else:
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in range(visible))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "record.json"
        cmd = [sys.executable, "-m", "mjxlab.cli", "bench", "lane_ppo", config, *overrides, "--chunks", str(chunks), "--out", str(out)]
        t = time.time()
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return {"command": " ".join(cmd[2:]), "error": f"timed out after {timeout_s} s"}
        if proc.returncode or not out.exists():
            return {"command": " ".join(cmd[2:]), "error": (proc.stderr or proc.stdout)[-2000:]}
        record = json.loads(out.read_text())
    record["process_wall_s"] = time.time() - t
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/lane_keeping.yaml")
    ap.add_argument("--counts", default="1,2,4,8", help="device counts to measure (those above the machine's are skipped)")
    ap.add_argument("--splits", default="per_env,global", help="ppo.minibatch_split values")
    ap.add_argument("--envs-per-device", type=int, default=4096)
    ap.add_argument("--chunks", type=int, default=3, help="timed chunks after the compiling one")
    ap.add_argument("--sweep-seeds-per-device", type=int, default=2, help="the sweep point: this many seeds per device on all of them (0: skip)")
    ap.add_argument("--timeout-s", type=int, default=900, help="per point")
    ap.add_argument("--cpu-devices", type=int, default=0, help="smoke test on this many host CPU devices instead of GPUs")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/multi_gpu_scaling.json"))
    args = ap.parse_args(argv)

    available = device_count(args.cpu_devices)
    counts = [n for n in (int(c) for c in args.counts.split(",")) if n <= available]
    if not counts or counts[0] != 1:
        raise SystemExit(f"need device count 1 first (the baseline) and at most {available} devices; got --counts {args.counts}")
    record: dict = {"benchmark": "multi_gpu_scaling", "config": args.config, "envs_per_device": args.envs_per_device,
                    "devices_available": available, "date": provenance.local_date(),
                    "command": provenance.script_command([__file__, *(argv or sys.argv[1:])], REPO), "points": []}

    def save() -> None:  # after every point: a run cut short keeps what it measured
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1))

    for split in args.splits.split(","):
        baseline = None
        for n in counts:
            overrides = [f"loop.devices={n}", f"ppo.num_envs={args.envs_per_device * n}", f"ppo.minibatch_split={split}", "loop.num_seeds=1"]
            result = bench(args.config, overrides, args.chunks, n, args.cpu_devices, args.timeout_s)
            point = {"kind": "scaling", "minibatch_split": split, "devices": n, "num_envs": args.envs_per_device * n, **result}
            steps = result.get("results", {}).get("env_steps_per_s")
            if steps and n == 1:
                baseline = steps
            if steps and baseline:
                point["scaling_efficiency"] = steps / (n * baseline)
            record["points"].append(point)
            record.setdefault("device", result.get("device"))
            eff = f", efficiency {point['scaling_efficiency']:.0%}" if "scaling_efficiency" in point else ""
            print(f"{split:>8} x{n}: " + (f"{steps:,.0f} env-steps/s{eff}" if steps else f"failed: {result.get('error', '')[-300:]}"), flush=True)
            save()
    if args.sweep_seeds_per_device:
        n = counts[-1]
        seeds = args.sweep_seeds_per_device * n
        overrides = [f"loop.devices={n}", f"loop.num_seeds={seeds}", f"ppo.num_envs={args.envs_per_device}", f"ppo.minibatch_split={args.splits.split(',')[0]}"]
        result = bench(args.config, overrides, args.chunks, n, args.cpu_devices, args.timeout_s)
        record["points"].append({"kind": "sweep", "devices": n, "num_seeds": seeds, **result})
        steps = result.get("results", {}).get("env_steps_per_s")
        print(f"sweep: {seeds} seeds on {n} devices: " + (f"{steps:,.0f} env-steps/s (all seeds)" if steps else f"failed: {result.get('error', '')[-300:]}"))
        save()
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

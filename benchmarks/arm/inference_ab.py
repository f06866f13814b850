"""Two or more arm policies timed side by side, interleaved, as the server runs them.

    python benchmarks/arm/inference_ab.py A.onnx B.onnx [...] [--threads 1 --threads 2] [--rounds 12]
        [--per-round 3] [--out benchmarks/results/arm_inference_ab.json]

On a shared or virtual machine the speed of the cores drifts over seconds, so timing one model
after the other can hand one of them a slow stretch (`profile_inference.py` runs them in turn:
it says where the time goes, not which file is faster). Here every model is loaded as the server
loads it (`ArmPolicy`, `--threads` intra-op threads), warmed up, and then the models take turns,
`--per-round` inferences each, for `--rounds` rounds, on one frame of the models' size. The record
has p50 / p90 / min per model and thread count, and each model's p50 over the first's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mjxlab.run import provenance as prov

REPO = Path(__file__).resolve().parents[2]
RESULTS = prov.results_dir(REPO / "benchmarks" / "results")


def interleaved_ms(policies: list, rounds: int, per_round: int, seed: int = 0) -> list[list[float]]:
    """Milliseconds per inference for each policy, the policies taking turns."""
    spec = policies[0].spec
    rng = np.random.default_rng(seed)
    image = rng.random((3, spec.image_height, spec.image_width), dtype=np.float32)
    state = np.asarray(spec.home_deg, np.float32)
    for policy in policies:
        for _ in range(3):
            policy.predict(image, state)
    times: list[list[float]] = [[] for _ in policies]
    for _ in range(rounds):
        for policy, out in zip(policies, times):
            for _ in range(per_round):
                t = time.perf_counter()
                policy.predict(image, state)
                out.append((time.perf_counter() - t) * 1e3)
    return times


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+", help="two or more arm policies (.onnx) of the same image size")
    p.add_argument("--threads", type=int, action="append", help="server intra-op threads, repeatable (default 1)")
    p.add_argument("--rounds", type=int, default=12)
    p.add_argument("--per-round", type=int, default=3)
    p.add_argument("--out", default=str(RESULTS / "arm_inference_ab.json"))
    args = p.parse_args(argv[1:])
    if len(args.models) < 2:
        p.error("give at least two models to compare")

    from mjxlab_deploy.arm.policy_runner import ArmPolicy

    doc = {**prov.record_header(argv, REPO, prov.cpu_device()), "models": args.models,
           "rounds": args.rounds, "per_round": args.per_round, "runs": []}
    for threads in args.threads or [1]:
        policies = [ArmPolicy(m, threads=threads) for m in args.models]
        sizes = {(pol.spec.image_height, pol.spec.image_width) for pol in policies}
        if len(sizes) != 1:
            sys.exit(f"inference_ab: the models take different image sizes {sorted(sizes)}; compare models of one size")
        load_before = prov.loadavg()
        times = interleaved_ms(policies, args.rounds, args.per_round)
        rows = [{"model": m, "p50_ms": round(float(np.percentile(t, 50)), 2), "p90_ms": round(float(np.percentile(t, 90)), 2),
                 "min_ms": round(min(t), 2), "inferences": len(t)} for m, t in zip(args.models, times)]
        for row in rows:
            row["p50_over_first"] = round(row["p50_ms"] / rows[0]["p50_ms"], 3)
            print(f"threads {threads}: {row['model']}: p50 {row['p50_ms']} ms, p90 {row['p90_ms']}, min {row['min_ms']} "
                  f"({row['p50_over_first']}x the first)", flush=True)
        doc["runs"].append({"threads": threads, "loadavg_before": load_before, "loadavg_after": prov.loadavg(), "models": rows})
        prov.write_record(doc, args.out)
    return doc


if __name__ == "__main__":
    main()

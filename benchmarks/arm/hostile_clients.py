"""Issue #16 on loopback with a real model: silent sockets against the arm, and the server's memory under fuzzing.

    python benchmarks/arm/hostile_clients.py --onnx act.onnx [--seconds 30] [--rate 5] [--fuzz-frames 10000]
        [--out benchmarks/results/arm_hostile_clients.json]

1. `mjxlab-arm-server MODEL` (its defaults: 8 clients, 2 s for a first message, 30 s idle) as a
   process on 127.0.0.1.
2. The attack: 8 silent TCP connections, each reopened every 1.9 s (just inside the first-message
   deadline, the pattern that locked the seed's server for good) and as soon as the server drops it.
3. Meanwhile `mjxlab-arm-client` with its default watchdog (hold after 1 s, home after 3 s) and the
   kinematic echo arm at `--rate` for `--seconds`: its statuses, exit code, achieved rate and loop
   period from its telemetry.
4. Then the server's resident memory (VmRSS) before and after `--fuzz-frames` fuzzed observations
   (`tests/deploy_arm/arm_testlib.fuzzed_frames`: truncations, absurd and lying lengths, broken JSON,
   bad fields, undecodable JPEGs, bit flips, noise), after a warm-up of a tenth as many, and whether
   it still answers.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mjxlab.run import provenance as prov

REPO = Path(__file__).resolve().parents[2]
RESULTS = prov.results_dir(REPO / "benchmarks" / "results")
sys.path.insert(0, str(REPO / "tests" / "deploy_arm"))  # the fuzzer and the silent sockets the tests use

from arm_testlib import SilentSockets, connect, fuzzed_frames, make_jpeg, process_rss_mib, round_trip, send_fuzzed  # noqa: E402


def start_server(model: str, log: Path) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "mjxlab_deploy.arm.server", model, "--port", "0", "--threads", "1", "--log-level", "WARNING"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)
    match = re.search(r"listening on [\d.]+:(\d+)", proc.stdout.readline())
    if not match:
        proc.kill()
        raise RuntimeError(f"server did not start; see {log}")
    return proc, int(match.group(1))


def run_client(port: int, rate: float, frames: int, csv: Path, log: Path) -> tuple[str, int]:
    cmd = [sys.executable, "-m", "mjxlab_deploy.arm.client", "--server", f"127.0.0.1:{port}", "--hal", "sim",
           "--image-size", "480x640", "--rate", str(rate), "--frames", str(frames), "--telemetry", str(csv)]
    done = subprocess.run(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, check=False)
    return " ".join(Path(c).name if c == sys.executable else c for c in cmd), done.returncode


def loop_summary(csv: Path, rate: float) -> dict:
    from mjxlab_deploy.arm.telemetry import achieved_rate_hz, read_rows

    rows = read_rows(csv)
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    # frame k started at its stamp (written when it ended) less its capture-to-actuation time
    gaps_ms = np.diff([float(r["wall_time"]) - float(r["total_ms"]) / 1e3 for r in rows]) * 1e3
    totals = np.array([float(r["total_ms"]) for r in rows])
    return {"frames": len(rows), "statuses": statuses, "achieved_rate_hz": round(achieved_rate_hz(rows), 4), "target_rate_hz": rate,
            "loop_period_ms": {"p50": round(float(np.percentile(gaps_ms, 50)), 2), "p99": round(float(np.percentile(gaps_ms, 99)), 2),
                               "max": round(float(gaps_ms.max()), 2)},
            "frame_total_ms": {"p50": round(float(np.percentile(totals, 50)), 2), "p99": round(float(np.percentile(totals, 99)), 2),
                               "max": round(float(totals.max()), 2)}}


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--onnx", required=True, help="the arm policy to serve (e.g. the export of configs/act_arm_quick.yaml)")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=5.0)
    p.add_argument("--fuzz-frames", type=int, default=10_000)
    p.add_argument("--workdir", default="/tmp/arm_hostile_clients")
    p.add_argument("--out", default=str(RESULTS / "arm_hostile_clients.json"))
    args = p.parse_args(argv[1:])
    import onnxruntime as ort

    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    doc: dict = {**prov.record_header(argv, REPO, f"{prov.cpu_device()}, onnxruntime {ort.__version__} CPU; "
                                                   "server, client and attacker on the same cores"),
                 "model": args.onnx}
    server, port = start_server(args.onnx, workdir / "server.log")
    try:
        silent = SilentSockets(("127.0.0.1", port), 8, reconnect_s=1.9)
        silent.start()
        silent.ready.wait(5.0)
        frames = int(round(args.seconds * args.rate))
        csv = workdir / "client.csv"
        t0 = time.monotonic()
        client_cmd, rc = run_client(port, args.rate, frames, csv, workdir / "client.log")
        attack_s = time.monotonic() - t0
        silent.finish()
        server_log = (workdir / "server.log").read_text()
        doc["attack"] = {"silent_sockets": 8, "reconnect_every_s": 1.9, "seconds": round(attack_s, 1),
                         "connections_opened": silent.connections,
                         "server_evictions_logged": server_log.count(" evicted: "),
                         "server_first_message_timeouts_logged": server_log.count("before completing a first message"),
                         "what_silent_peers_were_told": sorted({e.split(";")[0] for e in silent.errors_seen})[:4]}
        doc["client"] = {"command": client_cmd, "exit_code": rc, **loop_summary(csv, args.rate)}
        print(json.dumps({"attack": doc["attack"], "client": doc["client"]}, indent=1), flush=True)

        jpeg = make_jpeg(480, 640)
        with ThreadPoolExecutor(4) as pool:
            list(pool.map(lambda f: send_fuzzed(("127.0.0.1", port), f[1]), fuzzed_frames(jpeg, args.fuzz_frames // 10, seed=1)))
            before = process_rss_mib(server.pid)
            t0 = time.monotonic()
            kinds: dict[str, int] = {}
            batch = list(fuzzed_frames(jpeg, args.fuzz_frames, seed=2))
            for kind, _ in batch:
                kinds[kind] = kinds.get(kind, 0) + 1
            list(pool.map(lambda f: send_fuzzed(("127.0.0.1", port), f[1]), batch))
            fuzz_s = time.monotonic() - t0
        after = process_rss_mib(server.pid)
        with connect(("127.0.0.1", port)) as sock:
            still_serves = round_trip(sock, jpeg, 0).ok
        doc["fuzz"] = {"frames": args.fuzz_frames, "kinds": kinds, "warm_up_frames": args.fuzz_frames // 10,
                       "seconds": round(fuzz_s, 1), "server_rss_mib_before": round(before, 1), "server_rss_mib_after": round(after, 1),
                       "server_alive": server.poll() is None, "still_serves": still_serves}
        print(json.dumps(doc["fuzz"], indent=1), flush=True)
    finally:
        server.terminate()
        server.wait(10)
    prov.write_record(doc, args.out)
    return doc


if __name__ == "__main__":
    main()

"""The record of one `run.sh long` run (a training run spread over several device calls).

    python benchmarks/gpu/record_long.py RUN_DIR --logs CALL1/log-long.txt CALL2/log-long.txt ...
        --device-file CALL1/device.txt --commit SHA --command "LONG_TAG=... bash benchmarks/gpu/run.sh long"
        [--note TEXT] --out benchmarks/results/NAME.json

RUN_DIR is the run directory as it came back (`long_run.tgz` unpacked: config, metrics, summary,
eval/); a run that has not finished (a call cut it, or it is still to be resumed) is recorded with
a null summary. The logs are each call's `log-long.txt`, in call order. The record keeps what each
call did (the step it resumed from, where it stopped, its throughput lines), the run's summary and every
evaluation's summary, a thinned training curve, and the exported ONNX's sha256 where the log has one.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from mjxlab.run import provenance as prov
from mjxlab.run.rundir import read_jsonl

REPO = Path(__file__).resolve().parents[2]

RESUMED = re.compile(r"resumed from .* at (\w+) (\d+)")
STOPPED = re.compile(r"checkpoint saved at (\w+) ([\d,]+)")
RATE = re.compile(r"([\d.]+) (\w+)/s, ETA")
DONE = re.compile(r"^done in .*", re.M)
SHA = re.compile(r"^([0-9a-f]{64})\s+(\S+\.onnx)$", re.M)


def call_summary(log: str) -> dict:
    """What one call's log says: resumed at, stopped at (None: it finished or was cut), its steps/s lines."""
    resumed = RESUMED.search(log)
    stopped = STOPPED.search(log)
    rates = [float(m.group(1)) for m in RATE.finditer(log)]
    done = DONE.search(log)
    return {
        "resumed_at": int(resumed.group(2)) if resumed else 0,
        "stopped_at": int(stopped.group(2).replace(",", "")) if stopped else None,
        "finished": done.group(0) if done else None,
        "rate_median": sorted(rates)[len(rates) // 2] if rates else None,
        "rate_min_max": [min(rates), max(rates)] if rates else None,
    }


def run_started(name: str) -> str | None:
    """The start a run directory's name carries (`TASK-YYYYmmdd-HHMMSS`, the machine's clock: UTC on the device)."""
    m = re.search(r"(\d{4})(\d{2})(\d{2})-(\d{2})(\d{2})(\d{2})$", name)
    return "{}-{}-{}T{}:{}:{}+00:00".format(*m.groups()) if m else None


def thinned_curve(rows: list[dict], points: int = 50) -> list[dict]:
    stride = max(1, len(rows) // points)
    return rows[::stride] + ([rows[-1]] if rows and (len(rows) - 1) % stride else [])


def rate_between_rows(rows: list[dict]) -> dict | None:
    """Steps per second of training between consecutive metrics rows (median and range): the figure when the calls
    ran without a progress bar. The chunks that compiled (the first of each call) are the range's low end."""
    unit = next((u for u in ("env_steps", "optimizer_steps", "samples") if rows and u in rows[0]), None)
    rates = sorted((b[unit] - a[unit]) / (b["wall_clock_s"] - a["wall_clock_s"]) for a, b in zip(rows, rows[1:])
                   if unit and b.get(unit, 0) > a.get(unit, 0) and b.get("wall_clock_s", 0) > a.get("wall_clock_s", 0))
    return {"unit": f"{unit}/s", "median": rates[len(rates) // 2], "min_max": [rates[0], rates[-1]]} if rates else None


def evaluations(eval_dir: Path) -> dict:
    """Each evaluation's summary by name (the lane job writes eval/NAME/summary.json, the arm job eval/eval.json)."""
    found = {f.stem: f for f in eval_dir.glob("*.json")} | {f.parent.name: f for f in eval_dir.glob("*/summary.json")}
    return {name: json.loads(found[name].read_text()) for name in sorted(found)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--logs", type=Path, nargs="+", required=True, help="each call's log-long.txt, in call order")
    p.add_argument("--device-file", type=Path, required=True, help="a call's device.txt (nvidia-smi + jax line)")
    p.add_argument("--commit", required=True, help="the commit the calls carried")
    p.add_argument("--command", required=True, help="the run.sh invocation of the calls")
    p.add_argument("--note", default="")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    missing = [str(f) for f in [args.run_dir / "metrics.jsonl", args.device_file, *args.logs] if not f.exists()]
    if missing:
        sys.exit(f"record_long: missing {', '.join(missing)} (unpack long_run.tgz into RUN_DIR; pass each call's files)")
    summary = args.run_dir / "summary.json"
    rows = read_jsonl(args.run_dir / "metrics.jsonl")  # a call cut mid-write leaves a torn last line: skipped
    logs = [f.read_text() for f in args.logs]
    sha = [{"sha256": m.group(1), "file": m.group(2)} for log in logs for m in SHA.finditer(log)]
    doc = {
        "note": args.note,
        "device": args.device_file.read_text().strip(),
        "date": run_started(args.run_dir.name) or prov.utc_date(),
        "recorded": prov.utc_date(),
        "commit": args.commit,
        "command": args.command,
        "record_command": prov.script_command(repo=REPO),
        "run": args.run_dir.name,
        "config": (args.run_dir / "config.yaml").read_text() if (args.run_dir / "config.yaml").exists() else None,
        "calls": [call_summary(log) for log in logs],
        "finished": summary.exists(),
        "summary": json.loads(summary.read_text()) if summary.exists() else None,
        "eval": evaluations(args.run_dir / "eval"),
        "rate_between_rows": rate_between_rows(rows),
        "curve": thinned_curve(rows),
        "export_sha256": sha,
    }
    prov.write_record(doc, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

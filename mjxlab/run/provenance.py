"""Provenance for benchmark records: the commit, the date, the command, the device, the load.

The pieces every result JSON starts with: `benchmarks/` (arm/loopback_latency.py,
deploy/latency.py, tabletop/_record.py, multi_gpu_scaling.py), `mjxlab bench`
(tasks/lane_keeping/bench.py) and the exporters' `commit` metadata. Each caller keeps the keys and
formats of its own records (so that those in benchmarks/results/ stay comparable); this module
only stops them from each growing their own copy.

For a machine that gets a copy of the tree without .git and installs mjxlab from a wheel (the GPU
box, benchmarks/gpu/run.sh): MJXLAB_COMMIT names the commit, MJXLAB_RESULTS the results folder.
Paths are the caller's (its checkout, its results folder), never this file's: installed, it lies
outside the checkout.

Standard library only, imported lazily elsewhere: the arm benchmark's client process imports its
script for the replay camera and should not pay for jax.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def git(*args: str, cwd: str | Path | None = None) -> str:
    """stdout of `git ARGS` run in `cwd` (the process's own by default), stripped; "" where git is missing or fails."""
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=cwd, check=False).stdout.strip()
    except OSError:
        return ""


def commit(cwd: str | Path | None = None, *, dirty: bool = False, fallback: str = "unknown") -> str:
    """MJXLAB_COMMIT if set; else HEAD of the checkout at `cwd` (the process's own by default), with
    `-dirty` appended if `dirty` and the tree has changes (untracked files included); else `fallback`."""
    if os.environ.get("MJXLAB_COMMIT"):
        return os.environ["MJXLAB_COMMIT"]
    head = git("rev-parse", "HEAD", cwd=cwd)
    if head and dirty and git("status", "--porcelain", cwd=cwd):
        head += "-dirty"
    return head or fallback


def utc_date(timespec: str = "seconds") -> str:
    """Now in UTC, ISO 8601 (`datetime.isoformat`'s `timespec`: "seconds", "auto" for microseconds)."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec=timespec)


def local_date() -> str:
    """Now in local time with its UTC offset, e.g. 2026-01-31T14:05:09+0100."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def script_command(argv: list[str] | None = None, repo: str | Path | None = None, python: str = "python") -> str:
    """`python SCRIPT ARGS...` for `argv` (default `sys.argv`); SCRIPT relative to `repo` where it lies in it."""
    argv = list(sys.argv if argv is None else argv)
    script = argv[0]
    if repo is not None:
        path, root = Path(script).resolve(), Path(repo).resolve()
        if path.is_relative_to(root):
            script = str(path.relative_to(root))
    return " ".join([python, script, *argv[1:]])


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo; "unknown" where there is none."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return "unknown"
    for line in lines:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def cpu_device() -> str:
    """e.g. "AMD EPYC 7B13, 2 logical cores (x86_64)"."""
    return f"{cpu_model()}, {os.cpu_count()} logical cores ({platform.machine()})"


def jax_device() -> str:
    """JAX's first device as platform:kind, e.g. "gpu:NVIDIA H100 80GB HBM3" or "cpu:cpu"."""
    import jax

    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', '')}"


def backend_device() -> str:
    """The device a JAX script runs on, for its record: the CPU's model on the CPU backend (where
    `jax_device` would say only "cpu:cpu"), else `jax_device()`."""
    import jax

    return cpu_device() if jax.default_backend() == "cpu" else jax_device()


def loadavg() -> list[float]:
    """The 1, 5 and 15 minute load averages, 2 decimals: the machine may be shared."""
    return [round(x, 2) for x in os.getloadavg()]


def results_dir(default: str | Path) -> Path:
    """MJXLAB_RESULTS if set, else `default` (the caller's benchmarks/results)."""
    return Path(os.environ.get("MJXLAB_RESULTS") or default)


def record_header(argv: list[str], repo: str | Path, device: str) -> dict:
    """The keys a script's record starts with: device, date, commit (`-dirty` if the tree has
    changes), command (`python SCRIPT ARGS` relative to `repo`) and the load at the start."""
    return {"device": device, "date": utc_date(), "commit": commit(repo, dirty=True, fallback=""),
            "command": script_command(argv, repo), "loadavg_start": loadavg()}


def write_record(doc: dict, out: str | Path) -> Path:
    """Adds the load at the end, writes `doc` as indented JSON to `out` (folders made) and says where."""
    import json

    doc["loadavg_end"] = loadavg()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out}")
    return out

"""Shared provenance for tabletop benchmark JSONs: device, date, commit, command."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax

from mjxlab.run import provenance as prov

# MJXLAB_RESULTS / MJXLAB_COMMIT: for machines that get a copy of the tree without .git (the GPU box)
RESULTS = prov.results_dir(Path(__file__).resolve().parents[1] / "results")


def provenance() -> dict:
    return {"device": prov.jax_device(), "n_devices": jax.device_count(),
            "date": prov.utc_date("auto"),
            "commit": prov.commit(Path(__file__).parent, fallback="uncommitted"),
            "command": prov.script_command(python=Path(sys.executable).name)}


def save(name: str, figures: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({**provenance(), **figures}, indent=1, default=float))
    print(path.read_text())
    return path


def profile(fn, top: int = 12) -> dict:
    """A jax.profiler trace of one call of fn, summarised per trace process (host threads, each
    device stream): the ops with the most total time and their share (benchmarks/gpu/profile_update.py)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "gpu"))
    from profile_update import trace_of

    seconds, ops, totals = trace_of(fn, top)
    return {"traced_call_s": seconds, "process_event_ms": totals, "top_ops": ops}

"""Shared provenance for tabletop benchmark JSONs: device, date, commit, command."""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys
from pathlib import Path

import jax

# MJXLAB_RESULTS / MJXLAB_COMMIT: for machines that get a copy of the tree without .git (the GPU box)
RESULTS = Path(os.environ.get("MJXLAB_RESULTS", Path(__file__).resolve().parents[1] / "results"))


def provenance() -> dict:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    dev = jax.devices()[0]
    return {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "n_devices": jax.device_count(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "commit": os.environ.get("MJXLAB_COMMIT") or commit or "uncommitted",
            "command": " ".join([sys.executable.split("/")[-1]] + sys.argv)}


def save(name: str, figures: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({**provenance(), **figures}, indent=1, default=float))
    print(path.read_text())
    return path

"""``--sim-option KEY=VALUE``, the simulator settings of both CLIs, as keyword arguments.

``mjxlab-eyebot --sim`` passes them to ``LaneSim.from_track_file`` (latency, noise, ...),
``mjxlab-arm-client --sim-factory`` to the factory it names (camera size, placement, ...).
"""

from __future__ import annotations

import json
from typing import Sequence

SIM_OPTION_FLAG = "--sim-option"


def parse_sim_options(items: Sequence[str]) -> dict[str, object]:
    """``["height=48", "placement=[0.2,0.0]", "name=x"]`` -> keyword arguments; values are JSON
    where they parse (numbers, lists, true/false), the text itself otherwise."""
    options: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"{SIM_OPTION_FLAG} must be KEY=VALUE with KEY a Python identifier, got {item!r}")
        try:
            options[key] = json.loads(value)
        except ValueError:
            options[key] = value
    return options

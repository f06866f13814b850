"""Orbax checkpoints of a learner state, saved whole and restored onto a template.

A checkpoint directory holds numbered steps (the job's step unit: env steps, optimiser steps)
and, where the loop ranks evaluations, `best/`: the one checkpoint with the best evaluation so
far. `restore_checkpoint(directory, template, "last" | "best" | STEP)` reads either.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjxlab.errors import ConfigError

BEST = "best"


class Checkpointer:
    """Thin wrapper over `ocp.CheckpointManager`: numbered steps, keeps the newest few.

    Saving is synchronous: a checkpoint on disk is complete before training goes on, so a kill at
    any moment leaves the last finished checkpoint readable.
    """

    def __init__(self, directory: str | Path, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, meta: dict | None = None) -> None:
        host_state = jax.tree.map(np.asarray, state)
        args = ocp.args.Composite(state=ocp.args.StandardSave(host_state), meta=ocp.args.JsonSave(meta or {}))
        self._manager.save(int(step), args=args, force=True)
        self._manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def restore(self, template: Any, step: int | str | None = None) -> tuple[Any, dict]:
        """(tree, meta) of checkpoint `step`: a number, or None / "last" (the newest), or "best"."""
        which = parse_selector(step)
        if which == BEST:
            best = Checkpointer(self.directory / BEST)
            try:
                if best.latest_step() is None:
                    raise FileNotFoundError(f"no best checkpoint in {self.directory}: the run kept none (its training does not "
                                            "evaluate periodically, or loop.best_metric is unset); use --checkpoint last")
                return best.restore(template)
            finally:
                best.close()
        step = self.latest_step() if which == "last" else int(which)
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}: the run saved none yet")
        if step not in self.steps():
            raise ConfigError(f"--checkpoint {step}: no such checkpoint in {self.directory}; kept: "
                              f"{', '.join(map(str, self.steps())) or 'none'} (or last, best)")
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype), template)
        out = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        return out["state"], dict(out["meta"] or {})

    def meta(self, step: int | None = None) -> dict:
        """The JSON metadata saved beside a checkpoint (the latest one by default), without its arrays."""
        step = self.latest_step() if step is None else step
        if step is None:
            return {}
        return dict(self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"] or {})

    def close(self) -> None:
        self._manager.close()


def parse_selector(which: str | int | None) -> str:
    """'last' | 'best' | a step number, as a string; anything else is a ConfigError."""
    text = "last" if which is None else str(which).strip()
    if text in ("last", BEST) or text.isdigit():
        return text
    raise ConfigError(f"--checkpoint {which!r}: give last, best or a step number (a directory name under checkpoints/)")


def restore_checkpoint(directory: str | Path, template: Any, which: str | int | None = "last") -> tuple[Any, dict]:
    """(tree, meta) of the checkpoint `which` (last | best | STEP) in `directory`, onto `template`."""
    ckpt = Checkpointer(directory)
    try:
        return ckpt.restore(template, step=which)
    finally:
        ckpt.close()

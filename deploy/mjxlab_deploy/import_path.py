"""``package.module:name`` -> the callable it names, for every option that takes user code by
import path (``env.make`` in a training config, ``--sim-factory`` of the arm client)."""

from __future__ import annotations

import importlib
from typing import Any, Callable


def load_callable(spec: str, option: str, example: str) -> Callable[..., Any]:
    """The callable ``spec`` names; a ValueError that says which half is wrong, naming ``option``
    (e.g. ``"env.make"``) and showing ``example`` (a valid spec)."""
    module_name, sep, name = spec.partition(":")
    if not sep or not module_name or not name:
        raise ValueError(f"{option}={spec!r}: expected 'package.module:function', e.g. {example}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"{option}={spec!r}: cannot import {module_name!r} ({err}); "
                         "is it installed in this environment or on PYTHONPATH?") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ValueError(f"{option}={spec!r}: {module_name} has no callable {name!r}")
    return fn

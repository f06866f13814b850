"""Typed configs: YAML merged into frozen dataclasses, `key=value` overrides, clear errors.

A job's config is a frozen dataclass (hashable, so it can be a static argument of `jax.jit`).
The YAML file names its job with a top-level `task:` key; `load_config` looks the dataclass up in
the registry, merges the file and the overrides into it with omegaconf (which checks types), and
turns every mistake into a `ConfigError` that names the key and lists the valid ones.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import typing
from pathlib import Path
from typing import Any, Sequence, TypeVar

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

from mjxlab import registry
from mjxlab.errors import ConfigError

__all__ = ["ConfigError", "build", "config_hash", "load_config", "read_yaml", "to_dict", "to_yaml"]

T = TypeVar("T")


def _valid_keys(cls: type, dotted: str) -> list[str]:
    """The field names of the dataclass that holds the last part of `dotted`."""
    node = cls
    for part in dotted.split(".")[:-1]:
        hints = typing.get_type_hints(node)
        if part not in hints or not dataclasses.is_dataclass(hints[part]):
            break
        node = hints[part]
    return [f.name for f in dataclasses.fields(node)]


def build(cls: type[T], values: dict | None = None, overrides: Sequence[str] = ()) -> T:
    """Merge `values` (from YAML) and `key=value` overrides into dataclass `cls`."""
    base = OmegaConf.structured(cls)
    OmegaConf.set_readonly(base, False)
    try:
        layers = [base]
        if values:
            layers.append(OmegaConf.create(values))
        bad = [o for o in overrides if "=" not in o]
        if bad:
            raise ConfigError(f"override {bad[0]!r} is not of the form key=value (e.g. ppo.num_envs=64)")
        if overrides:
            layers.append(OmegaConf.from_dotlist(list(overrides)))
        merged = OmegaConf.merge(*layers)
        return OmegaConf.to_object(merged)
    except ConfigKeyError as err:
        key = str(getattr(err, "full_key", "") or "")
        valid = _valid_keys(cls, key) if key else []
        leaf = key.split(".")[-1]
        hint = difflib.get_close_matches(leaf, valid, n=1)
        msg = f"unknown config key {key!r}"
        if hint:
            msg += f" (did you mean {'.'.join(key.split('.')[:-1] + [hint[0]])!r}?)"
        msg += f"; valid keys here: {', '.join(valid)}"
        raise ConfigError(msg) from None
    except ValidationError as err:
        key = getattr(err, "full_key", "")
        first = str(err).splitlines()[0]
        raise ConfigError(f"bad value for config key {key!r}: {first}") from None
    except OmegaConfBaseException as err:
        raise ConfigError(f"config error: {str(err).splitlines()[0]}") from None


def read_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist (configs live in configs/, e.g. configs/lane_keeping_quick.yaml)")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Any:
    """Load a job config: the file's `task:` key picks the dataclass from the registry."""
    data = read_yaml(path)
    task = data.get("task")
    for o in overrides:
        if o.startswith("task="):
            task = o.split("=", 1)[1]
    if task is None:
        raise ConfigError(f"{path}: missing top-level key 'task' (one of: {', '.join(registry.task_names())})")
    cls = registry.task_config(task)
    return build(cls, data, overrides)


def to_dict(cfg: Any) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=list))


def to_yaml(cfg: Any) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def config_hash(cfg: Any) -> str:
    """A short stable hash of the resolved config (recorded in checkpoints and ONNX metadata)."""
    blob = json.dumps(to_dict(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]

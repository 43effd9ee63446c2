"""Experiment configs: a Python file with ``get_config()`` returning a ConfigDict.

``load_config(path, overrides)`` imports the file, applies ``a.b=value``
overrides (the value parsed as a Python literal and cast to the existing
field's type) and refuses unknown keys with a message listing the known ones.
"""

from __future__ import annotations

import ast
import importlib.util
import json
from pathlib import Path

import ml_collections


class ConfigError(ValueError):
    """A config file or an override that cannot be used."""


class UserError(Exception):
    """An error the user can fix (an unusable input file, source or checkpoint); the ``mreg`` command
    prints it without a traceback."""


def load_config(path, overrides=()):
    """Load ``get_config()`` from ``path`` and apply ``["a.b=v", ...]`` overrides."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"mreg_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # a broken config file: say which
        raise ConfigError(f"could not import config {path}: {type(e).__name__}: {e}") from e
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config {path} has no get_config() function")
    cfg = module.get_config()
    if isinstance(cfg, dict):
        cfg = ml_collections.ConfigDict(cfg)
    return apply_overrides(cfg, overrides)


def apply_overrides(cfg, overrides):
    """Apply ``["a.b=v", ...]`` to ``cfg`` in place (typed as ``set_key`` types them); returns ``cfg``."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        set_key(cfg, key.strip(), parse_value(raw))
    return cfg


def parse_value(raw):
    """Parse an override value as a Python literal, else keep it as a string."""
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return raw


def set_key(cfg, dotted, value):
    """Set ``cfg.a.b = value``; unknown keys raise ConfigError naming the known ones."""
    parts = dotted.split(".")
    node = cfg
    for i, p in enumerate(parts):
        known = sorted(node.keys()) if hasattr(node, "keys") else []
        if p not in known:
            where = ".".join(parts[:i]) or "<root>"
            raise ConfigError(f"unknown config key {dotted!r}: {where} has no field {p!r} (known: {', '.join(known)})")
        if i < len(parts) - 1:
            node = node[p]
    old = node[parts[-1]]
    if isinstance(old, bool) and not isinstance(value, bool):
        raise ConfigError(f"config key {dotted!r} is a bool; got {value!r}")
    if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(old, (tuple, list)) and isinstance(value, (tuple, list)):
        value = type(old)(value)
    if old is not None and not isinstance(value, type(old)) and not (isinstance(old, ml_collections.ConfigDict)):
        raise ConfigError(f"config key {dotted!r} has type {type(old).__name__}; got {value!r}")
    with node.unlocked() if hasattr(node, "unlocked") else _null():
        node[parts[-1]] = value


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def to_dict(cfg):
    """ConfigDict -> plain JSON-serialisable dict."""
    return json.loads(cfg.to_json_best_effort()) if hasattr(cfg, "to_json_best_effort") else dict(cfg)


def write_run_files(out_dir, cfg, results):
    """Write ``config.json`` (the resolved config) and ``results.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=2, sort_keys=True))
    (out / "results.json").write_text(json.dumps(results, indent=2, sort_keys=True, default=_json_default))
    return out / "results.json"


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")

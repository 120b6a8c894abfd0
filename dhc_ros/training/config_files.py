"""Reading a trainer's config file and checking its values: shared by `dhc-train` and `dhc-imitate`."""

from __future__ import annotations

import json
import math
import os
from typing import Any


class ConfigError(ValueError):
    """A bad training setting; the message names the source and the field."""


def check_scalar(name: str, kind: type, value: Any, source: str) -> None:
    """Raise `ConfigError` naming `source` and `name` unless `value` is a `kind` (bool, int, float
    or str; a bool is no number, an int is a float, a float must be finite)."""
    if kind is bool and not isinstance(value, bool):
        raise ConfigError(f"{source}: '{name}' must be true or false, got {value!r}")
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"{source}: '{name}' must be an integer, got {value!r}")
    if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ConfigError(f"{source}: '{name}' must be a number, got {value!r}")
    if kind is float and not math.isfinite(value):
        raise ConfigError(f"{source}: '{name}' must be finite, got {value!r}")
    if kind is str and not isinstance(value, str):
        raise ConfigError(f"{source}: '{name}' must be a string, got {value!r}")


def read_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """The mapping in a JSON or YAML config file (YAML when the name ends in .yaml/.yml)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: no such config file")
    with open(path, encoding="utf-8") as f:
        text = f.read()
    try:
        if path.endswith((".yaml", ".yml")):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # the parsers' own errors carry line and column
        raise ConfigError(f"{path}: cannot parse: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of field names, got {type(data).__name__}")
    return data

"""One config dataclass per component, read from ROS parameters or from a command line.

Each field has a default and `metadata={"help": ...}`; `declare` turns the fields into
ROS parameters with that text as their description, `add_arguments` into argparse
flags, `to_ros_args` writes a config back as `-p name:=value` for a child process, and
`describe` lists the parameters for a node's `--help`. Only bool, int, float and str fields
are used, so ROS types map one to one.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def _fields(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _kind(f: dataclasses.Field):
    kind = {"bool": bool, "int": int, "float": float, "str": str}.get(
        f.type if isinstance(f.type, str) else f.type.__name__
    )
    if kind is None:
        raise TypeError(f"config field {f.name}: type {f.type} is not bool/int/float/str")
    return kind


def argparse_help(text: str) -> str:
    """argparse reads help text as a %-format (for %(default)s): a literal '%' would crash `--help`."""
    return text.replace("%", "%%")


def _default(f: dataclasses.Field):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]


def describe(*sources) -> str:
    """`-p name:=default  help` lines for a node's `--help`, from config dataclasses and
    `(name, default, help)` tuples of parameters a node declares on its own."""
    rows: list[tuple[str, str]] = []
    for source in sources:
        if isinstance(source, tuple):
            name, default, text = source
            rows.append((f"{name}:={_ros_text(default)}", text))
        else:
            rows += [(f"{f.name}:={_ros_text(_default(f))}", f.metadata.get("help", "")) for f in _fields(source)]
    width = max(len(left) for left, _ in rows)
    return "\n".join(f"  -p {left.ljust(width)}  {text}" for left, text in rows)


def node_parser(prog: str, doc: str, *sources, options: str = "") -> argparse.ArgumentParser:
    """The parser of a node's command line outside `--ros-args`, whose `--help` lists the ROS
    parameters of `sources` (as `describe`); `options` names the node's own flags in the usage."""
    return argparse.ArgumentParser(
        prog=prog,
        usage=f"{prog} [-h]{options} --ros-args -p name:=value ...",
        description=doc.split("\n\n", maxsplit=1)[0],
        epilog=f"ROS parameters ({prog} --ros-args -p name:=value ...):\n" + describe(*sources),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def declare_one(node, param: tuple[str, Any, str], **descriptor):
    """Declare one `(name, default, help)` parameter (the form `describe` lists) and return its value."""
    from rcl_interfaces.msg import ParameterDescriptor

    name, default, text = param
    return node.declare_parameter(name, default, ParameterDescriptor(description=text, **descriptor)).value


def declare(node, cls: type[T]) -> T:
    """Declare every field of `cls` as a parameter of `node` and return the values read."""
    from rcl_interfaces.msg import ParameterDescriptor

    values: dict[str, Any] = {}
    for f in _fields(cls):
        kind = _kind(f)
        desc = ParameterDescriptor(description=f.metadata.get("help", ""))
        value = node.declare_parameter(f.name, _default(f), desc).value
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)  # `-p x:=1` arrives as an integer
        if not isinstance(value, kind):
            raise ValueError(f"parameter '{f.name}' must be {kind.__name__}, got {value!r}")
        values[f.name] = value
    return cls(**values)


def add_arguments(parser: argparse.ArgumentParser, cls, prefix: str = "", skip: tuple[str, ...] = ()) -> None:
    """Add `--<field-name>` flags (underscores become dashes) with the fields' help text."""
    for f in _fields(cls):
        if f.name in skip:
            continue
        kind = _kind(f)
        flag = "--" + prefix + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else None
        # callers use ArgumentDefaultsHelpFormatter for the default
        help_text = argparse_help(f.metadata.get("help", ""))
        if kind is bool:
            parser.add_argument(
                flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=help_text
            )
        else:
            parser.add_argument(flag, dest=f.name, type=kind, default=default, help=help_text)


def from_namespace(cls: type[T], ns: argparse.Namespace, **overrides) -> T:
    values = {f.name: getattr(ns, f.name) for f in _fields(cls) if hasattr(ns, f.name)}
    values.update(overrides)
    return cls(**values)


def to_ros_args(config) -> list[str]:
    """`["-p", "name:=value", ...]` for every field (strings quoted so YAML keeps them strings)."""
    out: list[str] = []
    for f in _fields(type(config)):
        out += ["-p", f"{f.name}:={_ros_text(getattr(config, f.name))}"]
    return out


def _ros_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    if isinstance(value, float):
        return repr(value)
    return str(value)

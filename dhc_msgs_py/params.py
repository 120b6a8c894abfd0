"""One config dataclass per component, read from ROS parameters or from a command line.

Each field has a default and `metadata={"help": ...}`; `declare` turns the fields into
ROS parameters with that text as their description, `add_arguments` into argparse
flags, `to_ros_args` writes a config back as `-p name:=value` for a child process, and
`describe` lists the parameters for a node's `--help`. Only bool, int, float and str fields
are used, so ROS types map one to one.

A node's parameters are declared with dynamic typing and checked here, so `-p max_steps:=abc`
is refused with one line naming the parameter instead of rclpy's type exception;
`check_ros_args` refuses, before rclpy starts, a missing or unreadable `--params-file`, and
any parameter name (in a file's section for the node, or after `-p`) that the node does not
declare, naming the nearest known one: ROS itself ignores such names silently.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import itertools
import os
import re
import sys
from typing import Any, TypeVar

T = TypeVar("T")


# Parameters rclpy declares on every node by itself.
ROS_OWN = ("use_sim_time", "start_type_description_service")
_KIND_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


class UsageExit(SystemExit):
    """A user's mistake on a command line: its one-line message goes to stderr, exit code 2, no traceback."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message
        print(message, file=sys.stderr, flush=True)

    def __str__(self) -> str:
        return self.message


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


def checked_value(name: str, value, kind: type):
    """`value` as `kind` (an integer for a float is fine), or ValueError naming the parameter."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)  # `-p x:=1` arrives as an integer
    if type(value) is not kind:
        hint = " (quote it to pass a string: -p name:=\"'text'\")" if kind is str else ""
        raise ValueError(f"parameter '{name}' must be {_KIND_NAMES[kind]}, got {value!r}{hint}")
    return value


def _declare_checked(node, name: str, default, descriptor):
    # Dynamic typing: a wrong type in an override reaches `checked_value` (one clear line) instead
    # of rclpy's InvalidParameterTypeException from inside declare_parameter.
    descriptor.dynamic_typing = True
    return checked_value(name, node.declare_parameter(name, default, descriptor).value, type(default))


def declare_one(node, param: tuple[str, Any, str], **descriptor):
    """Declare one `(name, default, help)` parameter (the form `describe` lists) and return its value."""
    from rcl_interfaces.msg import ParameterDescriptor

    name, default, text = param
    return _declare_checked(node, name, default, ParameterDescriptor(description=text, **descriptor))


def declare(node, cls: type[T]) -> T:
    """Declare every field of `cls` as a parameter of `node` and return the values read."""
    from rcl_interfaces.msg import ParameterDescriptor

    values: dict[str, Any] = {}
    for f in _fields(cls):
        _kind(f)
        desc = ParameterDescriptor(description=f.metadata.get("help", ""))
        values[f.name] = _declare_checked(node, f.name, _default(f), desc)
    return cls(**values)


def known_names(*sources) -> list[str]:
    """Every parameter name a node declares from `sources` (as `describe` takes them), rclpy's own too."""
    names = list(ROS_OWN)
    for source in sources:
        names += [source[0]] if isinstance(source, tuple) else [f.name for f in _fields(source)]
    return names


def _ros_arg_sections(argv: list[str]) -> list[str]:
    """The tokens inside `--ros-args ... [--]` sections of a command line."""
    out: list[str] = []
    inside = False
    for token in argv:
        if token == "--ros-args":
            inside = True
        elif token == "--":
            inside = False
        elif inside:
            out.append(token)
    return out


def _namespace_arg(tokens: list[str]) -> str:
    ns = "/"
    for flag, value in itertools.pairwise(tokens):
        if flag in ("-r", "--remap") and value.startswith("__ns:="):
            ns = "/" + value.split(":=", 1)[1].strip("/")
    return ns


def _section_pattern(key: str) -> re.Pattern:
    """A parameter file's node key (`dhc_world`, `/**`, `/**/dhc_world`, `/sim2/*`) as a regex on a node's FQN."""
    key = key if key.startswith("/") else "/" + key
    parts = []
    for piece in re.split(r"(/\*\*|\*)", key):
        parts.append({"/**": "(/[^/]+)*", "*": "[^/]*"}.get(piece, re.escape(piece)))
    return re.compile("".join(parts))


def _file_sections(data, prefix: str = "") -> list[tuple[str, dict]]:
    """`(node key, ros__parameters)` of a parameter file, nested namespaces joined with '/'."""
    out: list[tuple[str, dict]] = []
    if not isinstance(data, dict):
        return out
    for key, value in data.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict) and "ros__parameters" in value:
            params = value["ros__parameters"]
            out.append((name, params if isinstance(params, dict) else {}))
        elif isinstance(value, dict):
            out += _file_sections(value, name)
    return out


def _flat_names(params: dict, prefix: str = "") -> list[str]:
    names: list[str] = []
    for key, value in params.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        names += _flat_names(value, name) if isinstance(value, dict) else [name]
    return names


def _unknown(name: str, known: list[str]) -> str:
    near = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return f"unknown parameter '{name}'" + (f"; did you mean '{near[0]}'?" if near else f"; known: {', '.join(known)}")


def check_ros_args(argv: list[str], node_names: list[str], known: list[str]) -> None:
    """Refuse (ValueError, one line naming the file or flag) what ROS would ignore or crash on.

    `node_names`: the base names of the nodes this process creates (`dhc_world`, `dhc_agent_3`);
    `known`: the parameters they declare (`known_names`)."""
    tokens = _ros_arg_sections(argv)
    namespace = _namespace_arg(tokens)
    fqns = [f"{namespace.rstrip('/')}/{n}" for n in node_names]
    for flag, value in itertools.pairwise(tokens):
        if flag in ("-p", "--param"):
            name = value.split(":=", 1)[0]
            if ":=" not in value:
                raise ValueError(f"{flag} {value}: expected name:=value")
            if name not in known:
                raise ValueError(f"{flag} {value}: {_unknown(name, known)}")
        elif flag == "--params-file":
            _check_params_file(value, fqns, known)


def _check_params_file(path: str, fqns: list[str], known: list[str]) -> None:
    import yaml

    if not os.path.isfile(path):
        raise ValueError(f"--params-file {path}: no such file")
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"--params-file {path}: not a readable YAML parameter file ({reason})") from None
    sections = _file_sections(data)
    if not sections:
        raise ValueError(f"--params-file {path}: no '<node>: ros__parameters:' section")
    mine = [(key, params) for key, params in sections if any(_section_pattern(key).fullmatch(n) for n in fqns)]
    if not mine:
        keys = ", ".join(key for key, _ in sections)
        raise ValueError(
            f"--params-file {path}: no section for {', '.join(fqns[:3])}{' ...' if len(fqns) > 3 else ''} "
            f"(it has {keys}); name the node or use /** to apply to any"
        )
    for key, params in mine:
        for name in _flat_names(params):
            if name not in known:
                raise ValueError(f"--params-file {path}: section {key}: {_unknown(name, known)}")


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

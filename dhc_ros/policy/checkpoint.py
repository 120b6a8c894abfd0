"""Checkpoints: the authors' bare `state_dict` and the project's self-describing format.

Project format (a dict saved with `torch.save`):
    {"format": "dhc_ros.checkpoint/1", "config": NetConfig fields,
     "state_dict": {...}, "metadata": {how trained, steps, date, figures, ...}}
A bare upstream file is a `state_dict` alone and means the paper's architecture.

Loading never runs code from the file (`weights_only=True`), and a file is checked
completely (keys, shapes, finite values) before a network is handed out, so a node
never acts on a broken checkpoint.
"""

from __future__ import annotations

import dataclasses
import datetime
import io
import os
import pickle
from typing import Any

import torch

from dhc_ros.policy.contract import CheckpointError, NetConfig
from dhc_ros.policy.network import DHCNet

FORMAT = "dhc_ros.checkpoint/1"


@dataclasses.dataclass
class Checkpoint:
    net: DHCNet
    config: NetConfig
    metadata: dict[str, Any]
    path: str
    upstream: bool  # True for a bare state_dict in the authors' layout


def save_checkpoint(path: str | os.PathLike, net: DHCNet, metadata: dict[str, Any] | None = None, **extra) -> None:
    """Write `net` in the project format. `extra` entries (optimizer state, counters...)
    are stored beside it for the trainer; they must be tensors or plain data."""
    meta = {"saved": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    meta.update(metadata or {})
    payload = {
        "format": FORMAT,
        "config": net.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "metadata": meta,
        **extra,
    }
    tmp = f"{os.fspath(path)}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)  # a reader never sees half a file


def read_checkpoint_file(path: str | os.PathLike) -> Any:
    """The raw object in a checkpoint file, loaded without running code from it."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such checkpoint file")
    with open(path, "rb") as f:
        data = f.read()
    # torch writes a zip archive (current format) or a pickle stream (the legacy one); anything else,
    # say a text file, would otherwise fail deep in the unpickler with an opcode or KeyError.
    if data and not data.startswith((b"PK\x03\x04", b"\x80")):
        raise CheckpointError(f"{path}: not a torch checkpoint (neither a zip archive nor a pickle)")
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only refuses globals and opcodes it does not know; say which one, and never pass
        # on torch's generic advice to retry with weights_only=False.
        lines = [ln.strip() for ln in str(exc).splitlines()]
        keys = ("GLOBAL", "global", "Unsupported")
        detail = next((ln for ln in lines if any(k in ln for k in keys)), "not a weights-only file")
        raise CheckpointError(f"{path}: refused, the file needs code to load ({detail})") from None
    except Exception as exc:
        # A truncated or corrupt file fails deep inside torch with whatever error the damaged
        # bytes provoke (ValueError "negative seek", KeyError, UnicodeDecodeError, RuntimeError...).
        raise CheckpointError(f"{path}: not a readable torch file (truncated or corrupt: {exc!r})") from None


def load_checkpoint(path: str | os.PathLike, expect: NetConfig | None = None) -> Checkpoint:
    """Load and fully validate a checkpoint of either format.

    `expect` (optional) refuses a file whose architecture differs, e.g. to keep a running
    agent from switching to a network its neighbours cannot understand.
    """
    path = os.fspath(path)
    obj = read_checkpoint_file(path)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict (state_dict or project checkpoint), got {type(obj).__name__}")
    if "state_dict" in obj or "format" in obj:
        fmt = obj.get("format")
        if fmt != FORMAT:
            raise CheckpointError(f"{path}: key 'format' is {fmt!r}, expected {FORMAT!r}")
        for key in ("config", "state_dict"):
            if not isinstance(obj.get(key), dict):
                raise CheckpointError(f"{path}: key '{key}' missing or not a dict")
        try:
            config = NetConfig.from_dict(obj["config"])
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: key 'config': {exc}") from None
        state, metadata, upstream = obj["state_dict"], dict(obj.get("metadata") or {}), False
    else:
        config, state, metadata, upstream = NetConfig(), obj, {"source": "upstream state_dict"}, True
    if expect is not None and config != expect:
        diff = {
            f: (getattr(expect, f), getattr(config, f))
            for f in config.to_dict()
            if getattr(expect, f) != getattr(config, f)
        }
        raise CheckpointError(f"{path}: architecture differs from the running one (field: (running, file)) {diff}")
    net = DHCNet(config)
    check_state_dict(net, state, path)
    net.load_state_dict(state)
    net.eval()
    return Checkpoint(net, config, metadata, path, upstream)


def check_state_dict(net: DHCNet, state: dict, path: str) -> None:
    """Raise naming the first missing/unexpected key, wrong shape or non-finite tensor."""
    expected = net.state_dict()
    missing = [k for k in expected if k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: missing key '{missing[0]}'" + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    unexpected = [k for k in state if k not in expected]
    if unexpected:
        raise CheckpointError(
            f"{path}: unexpected key '{unexpected[0]}'"
            + (f" (+{len(unexpected) - 1} more)" if len(unexpected) > 1 else "")
        )
    for key, ref in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{path}: key '{key}' is a {type(value).__name__}, not a tensor")
        if tuple(value.shape) != tuple(ref.shape):
            raise CheckpointError(
                f"{path}: key '{key}' has shape {tuple(value.shape)}, the network expects {tuple(ref.shape)}"
            )
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{path}: key '{key}' holds non-finite values")

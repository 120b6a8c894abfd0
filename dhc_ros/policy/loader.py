"""The one policy loader of every runtime, without torch at its top level.

A checkpoint value names the file (either torch format, or a numpy policy `.npz`), '' the shipped
model, or `untrained[:SEED]` random weights; a backend names who computes: torch, or for an agent
that must fit on a robot ONNX Runtime (`onnx`) or plain numpy, both over an `.npz`'s weights.
torch is imported only when a `.pt` file or random weights are asked for, so an agent running a
torch-free backend on an `.npz` never loads it.
"""

from __future__ import annotations

import os
import sys

from dhc_ros.policy.contract import CheckpointError, NetConfig

SHIPPED = "dhc_default.pt"
SHIPPED_NUMPY = "dhc_default.npz"  # its export for the torch-free backends (dhc-export)
AUTO, TORCH, ONNX, NUMPY = "auto", "torch", "onnx", "numpy"
BACKENDS = (AUTO, TORCH, ONNX, NUMPY)

# The checkpoint value that asks for a randomly initialised network (`untrained:SEED` for
# another seed than 0): for tests and benchmarks, never a default.
UNTRAINED = "untrained"


def is_untrained(spec: str) -> bool:
    return spec == UNTRAINED or spec.startswith(UNTRAINED + ":")


def describe(spec: str) -> str:
    """How a checkpoint value reads in a log line."""
    if is_untrained(spec):
        return f"an UNTRAINED network (seed {_untrained_seed(spec)}), not the shipped model"
    return spec or default_checkpoint()


def _untrained_seed(spec: str) -> int:
    _, _, seed = spec.partition(":")
    try:
        return int(seed) if seed else 0
    except ValueError:
        raise CheckpointError(f"{spec}: expected '{UNTRAINED}' or '{UNTRAINED}:SEED' with an integer seed") from None


def load_policy(spec: str = "", expect: NetConfig | None = None, backend: str = AUTO):
    """The one way every runtime gets a policy from a checkpoint value.

    `spec` is a checkpoint path (either torch format, or a numpy policy `.npz` from `dhc-export`),
    '' for the shipped model, or `untrained` / `untrained:SEED`. `backend`: `onnx` (ONNX Runtime)
    and `numpy` compute without torch (a `.pt` is converted in this process, which then holds
    torch; an `.npz` never imports it), `torch` runs the training framework, `auto` takes onnx for
    `.npz` files and the shipped model (its export, checked against `dhc_default.pt` where that is
    present) and torch for other `.pt` files. `expect` refuses a network of another architecture
    (a running agent's neighbours must understand its messages). Raises `CheckpointError` naming
    the file."""
    if backend not in BACKENDS:
        raise CheckpointError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if is_untrained(spec):
        policy = _torch_policy(spec, expect)
    elif spec.endswith(".npz") or (not spec and backend != TORCH):
        if backend == TORCH:
            raise CheckpointError(f"{spec}: a numpy policy file runs on a torch-free backend (auto, onnx or numpy)")
        from dhc_ros.policy.numpy_net import load_npz

        path = spec or shipped_file(SHIPPED_NUMPY)
        source = _shipped_source() if not spec else None
        return load_npz(path, source=source, expect=expect, policy_class=_torch_free_class(backend))
    else:
        policy = _torch_policy(spec, expect)
    if backend in (ONNX, NUMPY):
        return _torch_free_class(backend).from_torch_policy(policy)
    return policy


def _torch_free_class(backend: str):
    if backend == NUMPY:
        from dhc_ros.policy.numpy_net import NumpyPolicy

        return NumpyPolicy
    from dhc_ros.policy.onnx_net import OnnxPolicy

    return OnnxPolicy


def _shipped_source() -> str | None:
    """The shipped `.pt` its export must come from, where installed beside it."""
    try:
        return default_checkpoint()
    except CheckpointError:
        return None


def _torch_policy(spec: str, expect: NetConfig | None):
    from dhc_ros.policy.checkpoint import load_checkpoint
    from dhc_ros.policy.inference import DHCPolicy

    if is_untrained(spec):
        policy = DHCPolicy.untrained(_untrained_seed(spec))
        if expect is not None and policy.config != expect:
            raise CheckpointError(f"{spec}: architecture differs from the running one")
        return policy
    path = spec or default_checkpoint()
    ckpt = load_checkpoint(path, expect=expect)
    try:
        return DHCPolicy(ckpt.net, ckpt.metadata)
    except ValueError as err:  # a malformed `action_selection` in the metadata
        raise CheckpointError(f"{path}: metadata: {err}") from None


def shipped_file(name: str) -> str:
    """A file of the shipped model (`dhc_default.pt`, its numpy export `dhc_default.npz`).

    In a checkout it is in `models/` beside the packages; installed (a wheel, pip or colcon),
    `share/dhc_ros/models/` under the install prefix (setup.py's data_files), found from this
    environment, from the prefix the package sits in, or from AMENT_PREFIX_PATH as the ament index
    would. Raises `CheckpointError` naming where it looked."""
    here = os.path.dirname(os.path.abspath(__file__))
    packages = os.path.dirname(os.path.dirname(here))  # the checkout, or site-packages
    share = os.path.join("share", "dhc_ros", "models", name)
    prefixes = [sys.prefix, os.path.dirname(os.path.dirname(os.path.dirname(packages)))]
    prefixes += [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    candidates = [os.path.join(packages, "models", name)] + [os.path.join(p, share) for p in prefixes]
    for path in candidates:
        if os.path.isfile(path):
            return path
    looked = ", ".join(dict.fromkeys(candidates))
    raise CheckpointError(f"the shipped model's {name} is not installed; looked in {looked}")


def default_checkpoint() -> str:
    """The shipped model, the checkpoint every command runs unless told otherwise."""
    return shipped_file(SHIPPED)

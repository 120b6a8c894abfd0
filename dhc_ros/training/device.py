"""Where a trainer's optimizer runs, and whether bfloat16 autocast would be emulated there."""

from __future__ import annotations

import sys

import torch


def cpu_has_bfloat16(cpuinfo: str = "/proc/cpuinfo") -> bool | None:
    """Whether the CPU computes bfloat16 in hardware (AVX512-BF16 or AMX); None where `cpuinfo`
    cannot be read (not Linux), so nothing is claimed either way."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            flags = {w for line in f if line.startswith("flags") for w in line.split(":", 1)[1].split()}
    except OSError:
        return None
    return bool(flags & {"avx512_bf16", "amx_bf16"})


def warn_if_bf16_emulated(device: torch.device, enabled: bool) -> bool:
    """Print a warning (and return True) when bfloat16 autocast is asked for on a CPU that would
    emulate it: on an AMD EPYC without AVX512-BF16, `dhc-imitate --bf16-autocast 1` trained 15 times
    fewer agent-ticks per second than float32, where an AMX CPU trains 1.8 times more."""
    if not enabled or device.type != "cpu" or cpu_has_bfloat16() is not False:
        return False
    print(
        "warning: bf16_autocast is on, but this CPU has no bfloat16 units (no avx512_bf16 or amx_bf16 in "
        "/proc/cpuinfo): torch emulates bfloat16 and training runs many times slower than in float32. "
        "Turn bf16_autocast off here.",
        file=sys.stderr,
        flush=True,
    )
    return True


def pick_device(choice: str) -> torch.device:
    if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise RuntimeError("device 'cuda' requested but torch sees no CUDA device")
        return torch.device("cuda")
    return torch.device("cpu")

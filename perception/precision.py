"""The precision the corner network runs in, chosen by what the machine supports.

`default_precision()` is "bf16" only where bf16 matmuls are native (CPU flags avx512_bf16 or
amx_bf16, or a CUDA GPU that supports it), else "fp32": without native bf16 torch emulates it
and bf16 autocast is about ten times slower. `resolve_precision("auto")` applies it; the
trainer records its choice and reason (`default_precision_reason`) in the run's config.
"""

from __future__ import annotations

import functools
import math
import time

import torch

from perception.exceptions import InvalidInputError

__all__ = [
    "PRECISIONS",
    "PRECISION_CHOICES",
    "autocast",
    "default_precision",
    "default_precision_reason",
    "resolve_precision",
]

PRECISIONS = ("bf16", "fp32")  # bf16 autocast (the training precision) or plain fp32
PRECISION_CHOICES = ("auto", *PRECISIONS)  # "auto": `default_precision` of the device


def autocast(device: torch.device | str, precision: str = "bf16") -> torch.autocast:
    """The context the network runs in: bf16 autocast for precision "bf16", none for "fp32"."""
    device_type = device if isinstance(device, str) else device.type
    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bf16")


_NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def _cpu_flags() -> set[str] | None:
    """The x86 feature flags of /proc/cpuinfo (None: unreadable, or not a Linux x86 CPU)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return None


def _probe_bf16_faster() -> bool:
    """A short timing (a few ms once torch's kernels are loaded): is a bf16 matmul of the
    network's size ([128, 128] x [128, 128]: a view's tokens x the small config's dim) clearly
    (by 20 %) faster than the same in fp32 on this CPU? Best of 3, after 3 warm-up calls
    (the first fp32 calls pay a one-off set-up of tens of ms)."""
    a, b = torch.randn(128, 128), torch.randn(128, 128)
    pairs = ((a, b), (a.bfloat16(), b.bfloat16()))
    best = [math.inf, math.inf]
    for rep in range(6):
        for i, (x, y) in enumerate(pairs):
            t = time.perf_counter()
            x @ y
            if rep >= 3:
                best[i] = min(best[i], time.perf_counter() - t)
    return best[1] < 0.8 * best[0]


@functools.cache
def _choose_precision(device_type: str) -> tuple[str, str]:
    if device_type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return "bf16", "this GPU supports bf16"
        return "fp32", "this GPU has no bf16"
    if device_type != "cpu":
        return "fp32", f"no bf16 check for device {device_type!r}"
    flags = _cpu_flags()
    if flags is not None:
        native = sorted(flags.intersection(_NATIVE_BF16_FLAGS))
        if native:
            return "bf16", f"this CPU has native bf16 ({', '.join(native)})"
        return "fp32", "this CPU has no native bf16"
    if _probe_bf16_faster():
        return "bf16", "no CPU flags readable; a bf16 matmul timed faster than fp32"
    return "fp32", "no CPU flags readable; a bf16 matmul timed no faster than fp32"


def default_precision(device: torch.device | str = "cpu") -> str:
    """The precision the network runs fastest in on this machine: "bf16" only where bf16
    matmuls are native, else "fp32".

    Why: without native bf16 torch emulates it, and bf16 autocast is slow. On an AMD EPYC with
    AVX2 only (no AVX-512) the trainer's bf16 autocast trained at 4.1-4.4 samples/s where fp32
    gave 40-47 samples/s, ten times faster, on the same run (`small` config, batch 16,
    2 threads). CPU: "bf16" when /proc/cpuinfo lists avx512_bf16 or amx_bf16; where the flags
    cannot be read (not Linux, not x86), a short probe (a few ms) times a bf16 against an
    fp32 matmul of the network's size. CUDA: "bf16" when `torch.cuda.is_bf16_supported()`.
    A pure function of the machine, decided once per process (cached)."""
    return _choose_precision(device if isinstance(device, str) else device.type)[0]


def default_precision_reason(device: torch.device | str = "cpu") -> str:
    """Why `default_precision(device)` chose what it did, in words (for logs)."""
    return _choose_precision(device if isinstance(device, str) else device.type)[1]


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """ "auto" -> `default_precision(device)`; "bf16" / "fp32" as they are; else
    InvalidInputError naming the valid choices."""
    if precision not in PRECISION_CHOICES:
        raise InvalidInputError(
            f"precision must be one of {', '.join(PRECISION_CHOICES)}, got {precision!r}"
        )
    return default_precision(device) if precision == "auto" else precision

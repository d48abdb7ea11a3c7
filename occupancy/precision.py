"""Numeric precision choice: bf16 autocast where the hardware runs it fast, fp32 elsewhere."""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch

PRECISIONS = ("auto", "bf16", "fp32")


def cpu_has_bf16() -> bool:
    """True when /proc/cpuinfo lists avx512_bf16 or amx_bf16 (x86 CPUs that compute bf16 natively)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_precision(requested: str, device: torch.device) -> str:
    """'auto' | 'bf16' | 'fp32' -> 'bf16' or 'fp32' for `device`."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be auto, bf16 or fp32, got {requested!r}")
    if requested != "auto":
        return requested
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_bf16() else "fp32"


def autocast(precision: str, device: torch.device):
    """Context manager: bf16 autocast on `device`, or nothing for fp32."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def inference_dtype(precision: str) -> torch.dtype:
    """'bf16' | 'fp32' -> the dtype the renderer MLP's weights take at inference (`FrozenField`)."""
    return torch.bfloat16 if precision == "bf16" else torch.float32

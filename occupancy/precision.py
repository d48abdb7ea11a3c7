"""Numeric precision names and choice: bf16 autocast where the hardware runs it fast, fp32 elsewhere.

The names import without torch (the command line builds its choices from them); the functions import it on use.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

COMPUTE_PRECISIONS = ("bf16", "fp32")  # what the renderer MLP runs in
PRECISIONS = ("auto", *COMPUTE_PRECISIONS)  # what a caller may ask for: auto resolves to one of COMPUTE_PRECISIONS
ONNX_PRECISIONS = ("auto", "fp32", "int8")  # of the exported graphs: auto takes int8 where the model folder has it


def cpu_has_bf16() -> bool:
    """True when /proc/cpuinfo lists avx512_bf16 or amx_bf16 (x86 CPUs that compute bf16 natively)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_precision(requested: str, device: torch.device) -> str:
    """'auto' | 'bf16' | 'fp32' -> 'bf16' or 'fp32' for `device`."""
    import torch

    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {requested!r}")
    if requested != "auto":
        return requested
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_bf16() else "fp32"


def autocast(precision: str, device: torch.device):
    """Context manager: bf16 autocast on `device`, or nothing for fp32."""
    import torch

    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def inference_dtype(precision: str) -> torch.dtype:
    """'bf16' | 'fp32' -> the dtype the renderer MLP's weights take at inference (`FrozenField`)."""
    import torch

    return torch.bfloat16 if precision == "bf16" else torch.float32

"""The OpenMP wait policy of the serving processes: torch's OpenMP workers passive instead of spinning.

The engine's stages alternate between thread pools on few cores (torch's OpenMP, onnxruntime's, the compiled loops'
threads). OpenMP workers that spin-wait after each parallel region (libgomp's default, for milliseconds) take the
cores from the stage that follows (2 cores, 5 processes of each alternated: the standard request 208-272 ms with
spinning workers against 185-238 passive, 22-34 ms less in every pair). OpenMP reads OMP_WAIT_POLICY once, when torch
loads it, so the processes that serve (`occupancy serve`, `bench`, `eval` and the service package) set it before
they load torch. This module must not import torch.
"""

from __future__ import annotations

import os
import sys


def prefer_passive_workers() -> None:
    """OMP_WAIT_POLICY=PASSIVE for this process where torch is not loaded yet and the environment sets no policy (an
    empty value sets none)."""
    if "torch" not in sys.modules and not os.environ.get("OMP_WAIT_POLICY", "").strip():
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


def passive_workers() -> bool:
    """Whether torch's OpenMP workers run passive: the policy in the environment, as torch read it when it loaded."""
    return os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == "PASSIVE"

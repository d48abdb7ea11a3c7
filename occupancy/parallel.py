"""Compiled kernels that release the GIL, run in parts on torch's thread count."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch


def run_in_parts(kernel, n: int, *args, min_per_part: int = 1024) -> None:
    """kernel(*args, lo, hi) over [0, n) in contiguous parts of at least `min_per_part`, one per torch thread."""
    parts = max(min(torch.get_num_threads(), n // min_per_part), 1)
    if parts == 1:
        kernel(*args, 0, n)
        return
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)
    with ThreadPoolExecutor(parts) as pool:
        list(pool.map(lambda i: kernel(*args, int(bounds[i]), int(bounds[i + 1])), range(parts)))

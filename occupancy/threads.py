"""Threads for the compiled loops (numba, nogil): one pool per process, the work split into parts."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numpy as np
import torch


@cache
def worker_pool(workers: int) -> ThreadPoolExecutor:
    """The process's `workers` threads, made once (a new pool per call costs ~0.2 ms)."""
    return ThreadPoolExecutor(workers, thread_name_prefix="compiled")


def run_in_parts(loop: Callable, items: np.ndarray, *args, min_part: int = 1024) -> None:
    """loop(part, *args) on parts of the index array `items`, one part per torch thread (none under min_part
    items), side by side; the loop must release the GIL and write only its own items' outputs."""
    parts = np.array_split(items, max(min(torch.get_num_threads(), len(items) // min_part), 1))
    if len(parts) == 1:
        loop(items, *args)
        return
    list(worker_pool(len(parts)).map(lambda part: loop(part, *args), parts))

"""The compiled loops (numba): the decorator, with an on-disk cache where one can be written, and the threads
they run on (the work split into parts, side by side), which also run other calls that release the GIL."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import torch


def compiled(loop: Callable) -> Callable:
    """numba.njit(nogil=True) with numba's on-disk cache, so that each new process (a server, a worker) loads the
    machine code instead of compiling it again (about 7 s for the engine's loops); without the cache where numba
    finds no writable place for it (a read-only install and home). numba keys the cache on the loop's own source
    file: values the loop reads from other modules must come in as arguments."""
    try:
        return numba.njit(nogil=True, cache=True)(loop)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(loop)


_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def worker_pool(workers: int) -> ThreadPoolExecutor:
    """The process's pool of `workers` threads, made once per size (a new pool per call costs ~0.2 ms)."""
    with _pools_lock:
        if workers not in _pools:
            _pools[workers] = ThreadPoolExecutor(workers, thread_name_prefix="compiled")
        return _pools[workers]


def side_by_side(loop: Callable, arg_lists: list[tuple]) -> None:
    """loop(*args) for each of `arg_lists` at once: the first on the calling thread, the others in `worker_pool`.
    The calls must release the GIL, write only their own outputs and not call side_by_side."""
    others = (
        [worker_pool(len(arg_lists) - 1).submit(loop, *args) for args in arg_lists[1:]] if len(arg_lists) > 1 else []
    )
    try:
        loop(*arg_lists[0])
    finally:  # the other calls end before the caller goes on, whatever the first one did
        for future in others:
            future.result()


def run_in_parts(loop: Callable, items: np.ndarray, *args, min_part: int = 1024, interleaved: bool = False) -> None:
    """loop(part, *args) on parts of the index array `items`, side by side (`side_by_side`), one part per torch
    thread and each of at least min_part items (one part when there are fewer). The parts are consecutive runs of
    `items`, or with `interleaved` every n-th item (part i: items[i::n]), which balances the threads where the work
    per item varies smoothly along `items` (rays in pixel order: the image's lower half may hold all the objects)."""
    n = max(min(torch.get_num_threads(), len(items) // min_part), 1)
    parts = [items[i::n] for i in range(n)] if interleaved else np.array_split(items, n)
    side_by_side(loop, [(part, *args) for part in parts])


def map_side_by_side(call: Callable, items: Sequence) -> list:
    """[call(item) for item in items], up to torch's thread count at once (`worker_pool`), for calls that release the
    GIL (image decoders). All calls end before it returns; an exception is the first item's, in the items' order."""
    workers = max(min(torch.get_num_threads(), len(items)), 1)
    if workers == 1:
        return [call(item) for item in items]
    futures = [worker_pool(workers).submit(call, item) for item in items]
    errors = [f.exception() for f in futures]  # waits for each
    first = next((e for e in errors if e is not None), None)
    if first is not None:
        raise first
    return [f.result() for f in futures]

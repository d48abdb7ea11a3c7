"""Backpressure: at most `concurrency` inferences run at once (in a dedicated thread pool), at most `queue` more
wait for a slot; anything beyond is refused at once (the route answers 503 with Retry-After)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")


class AtCapacity(Exception):
    """Every compute slot and every queue place is taken."""


class InferenceLimiter:
    def __init__(self, concurrency: int, queue: int):
        self.concurrency = concurrency
        self.queue = queue
        self.executor = ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="inference")
        self._slots: asyncio.Semaphore | None = None
        self.running = 0  # computing now
        self.waiting = 0  # admitted, waiting for a slot

    @property
    def slots(self) -> asyncio.Semaphore:
        if self._slots is None:
            self._slots = asyncio.Semaphore(self.concurrency)
        return self._slots

    async def run(self, fn: Callable[[], T]) -> tuple[T, float]:
        """Run `fn` in the pool; returns (result, seconds waited for a slot). Raises AtCapacity when full.

        A slot is held until the thread finishes, even when the client goes away meanwhile (a cancelled request
        cannot make more than `concurrency` computations run at once).
        """
        if self.running + self.waiting >= self.concurrency + self.queue:
            raise AtCapacity()
        self.waiting += 1
        t0 = time.perf_counter()
        try:
            await self.slots.acquire()
        finally:
            self.waiting -= 1
        waited = time.perf_counter() - t0
        self.running += 1
        loop = asyncio.get_running_loop()
        try:
            fut = loop.run_in_executor(self.executor, fn)
        except BaseException:
            self._release()
            raise
        fut.add_done_callback(self._done)
        return await asyncio.shield(fut), waited

    def _done(self, fut: asyncio.Future) -> None:
        if not fut.cancelled():
            fut.exception()  # retrieved here so an abandoned request's error is not reported as never retrieved
        self._release()

    def _release(self) -> None:
        self.running -= 1
        self.slots.release()

    async def run_unlimited(self, fn: Callable[[], T]) -> T:
        """Run `fn` in the same pool without admission control (start-up work)."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn)

    def shutdown(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=False)

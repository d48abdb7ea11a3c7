"""Admission and backpressure. A request takes a ticket before its body is read: at most `concurrency + queue`
tickets exist at once, anything beyond is refused at once (the route answers 503 with Retry-After), so waiting
bodies cannot multiply memory. A ticket's inference runs in a dedicated pool of `concurrency` threads, waiting for
a free thread only until the request's deadline.

A thread runs until its work returns. Work checks its deadline cooperatively (`occupancy.deadline`); should it
not, the request is still answered at its deadline and the thread's slot stays taken (`oldest_busy_s` tells the
health checks), so no more than `concurrency` computations ever run at once.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from occupancy.deadline import Deadline, DeadlineExceeded

T = TypeVar("T")

# a thread that ignores its deadline still answers this much later at most
DEADLINE_SLACK_S = 0.25


class AtCapacity(Exception):
    """Every compute slot and every queue place is taken."""


class Ticket:
    """One admitted request; `release` (or leaving the `with` block) gives its place back."""

    def __init__(self, limiter: InferenceLimiter):
        self.limiter = limiter
        self.released = False

    def __enter__(self) -> Ticket:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def release(self) -> None:
        if not self.released:
            self.released = True
            self.limiter.admitted -= 1

    async def run(self, fn: Callable[[], T], deadline: Deadline) -> T:
        """Run `fn` in the pool once a slot is free. DeadlineExceeded when no slot frees up in time, when `fn`
        raises it, or when `fn` is still running DEADLINE_SLACK_S after the deadline (its slot stays taken)."""
        lim = self.limiter
        await lim.acquire_slot(deadline)
        job = next(lim._job_ids)
        lim.busy_since[job] = time.monotonic()
        loop = asyncio.get_running_loop()
        try:
            fut = loop.run_in_executor(lim.executor, fn)
        except BaseException:
            lim._release(job)
            raise
        fut.add_done_callback(lambda f: lim._done(f, job))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), deadline.remaining() + DEADLINE_SLACK_S)
        except TimeoutError:
            raise DeadlineExceeded("compute") from None


class InferenceLimiter:
    def __init__(self, concurrency: int, queue: int):
        self.concurrency = concurrency
        self.queue = queue
        self.executor = ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="inference")
        self.cancel = threading.Event()  # set at shutdown: every deadline made by `deadline` expires
        self._slots: asyncio.Semaphore | None = None
        self._job_ids = itertools.count()
        self.busy_since: dict[int, float] = {}  # job -> monotonic start, while its thread runs
        self.admitted = 0  # tickets held: reading, parsing, waiting for a slot or computing

    @property
    def slots(self) -> asyncio.Semaphore:
        if self._slots is None:
            self._slots = asyncio.Semaphore(self.concurrency)
        return self._slots

    @property
    def running(self) -> int:
        """Threads computing now (abandoned ones included)."""
        return len(self.busy_since)

    @property
    def waiting(self) -> int:
        """Admitted requests not computing (reading their body, parsing or waiting for a slot)."""
        return max(self.admitted - self.running, 0)

    async def acquire_slot(self, deadline: Deadline) -> None:
        """Take a compute slot, waiting at most until `deadline` (DeadlineExceeded("queue")); a slot acquired in
        the same instant as the timeout or a cancellation is given back, never lost."""
        acquire = asyncio.ensure_future(self.slots.acquire())
        try:
            await asyncio.wait({acquire}, timeout=deadline.remaining())
        except BaseException:
            self._abandon(acquire)
            raise
        if acquire.done() and not acquire.cancelled() and acquire.exception() is None:
            return
        self._abandon(acquire)
        raise DeadlineExceeded("queue")

    def _abandon(self, acquire: asyncio.Future) -> None:
        """Give back the slot of an acquire that is no longer wanted (or cancel it while it still waits)."""
        if not acquire.done():
            acquire.cancel()  # a pending acquire raises CancelledError at its next step and holds nothing
        elif not acquire.cancelled() and acquire.exception() is None:
            self.slots.release()

    def admit(self) -> Ticket:
        """A ticket, or AtCapacity when `concurrency + queue` are held (checked before any of the body is read)."""
        if self.admitted >= self.concurrency + self.queue:
            raise AtCapacity()
        self.admitted += 1
        return Ticket(self)

    def deadline(self, seconds: float) -> Deadline:
        """A deadline `seconds` from now that also expires at shutdown."""
        return Deadline(seconds, self.cancel)

    def oldest_busy_s(self) -> float:
        """Seconds the longest-running thread has been busy (0 when idle)."""
        if not self.busy_since:
            return 0.0
        return time.monotonic() - min(self.busy_since.values())

    def _done(self, fut: asyncio.Future, job: int) -> None:
        if not fut.cancelled():
            fut.exception()  # retrieved here so an abandoned request's error is not reported as never retrieved
        self._release(job)

    def _release(self, job: int) -> None:
        self.busy_since.pop(job, None)
        self.slots.release()

    async def run_unlimited(self, fn: Callable[[], T]) -> T:
        """Run `fn` in the same pool without admission control (start-up work)."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn)

    def shutdown(self, grace_s: float) -> bool:
        """Expire every deadline, then wait up to `grace_s` for the threads; False if one is still running."""
        self.cancel.set()
        self.executor.shutdown(wait=False, cancel_futures=True)
        end = time.monotonic() + grace_s
        for thread in list(getattr(self.executor, "_threads", ())):
            thread.join(max(end - time.monotonic(), 0.0))
        return not any(t.is_alive() for t in getattr(self.executor, "_threads", ()))

"""Cooperative deadlines: long work checks a `Deadline` at stage and chunk boundaries and stops with
`DeadlineExceeded` once it has passed or was cancelled (server shutdown), so a compute slot is never held for long
after its request's time is up."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class DeadlineExceeded(Exception):
    """The work's deadline passed (or it was cancelled) at `stage`."""

    def __init__(self, stage: str, cancelled: bool = False):
        super().__init__(f"{'cancelled' if cancelled else 'deadline passed'} at {stage}")
        self.stage = stage
        self.cancelled = cancelled


class Deadline:
    """Expires `seconds` after creation (None: never), or when `cancel` is set (shared by all work of a server)."""

    def __init__(
        self,
        seconds: float | None = None,
        cancel: threading.Event | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.clock = clock
        self.expires_at = None if seconds is None else clock() + seconds
        self.cancel = cancel

    def remaining(self) -> float:
        """Seconds left (inf without a time limit, 0 once cancelled or passed)."""
        if self.cancel is not None and self.cancel.is_set():
            return 0.0
        if self.expires_at is None:
            return float("inf")
        return max(self.expires_at - self.clock(), 0.0)

    def expired(self) -> bool:
        return self.remaining() <= 0.0

    def check(self, stage: str) -> None:
        """Raise DeadlineExceeded naming `stage` when the time is up."""
        if self.cancel is not None and self.cancel.is_set():
            raise DeadlineExceeded(stage, cancelled=True)
        if self.expires_at is not None and self.clock() >= self.expires_at:
            raise DeadlineExceeded(stage)


NO_DEADLINE = Deadline()

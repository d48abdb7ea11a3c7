"""The HTTP/1.1 connection protocol the server runs (uvicorn's h11 one, with a request-head timeout)."""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.h11_impl import H11Protocol


class HeaderTimeoutH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a request-head timeout: a connection that has not sent a whole request head
    within `timeout_keep_alive` (`keep_alive_s`) of opening, or of its last answer, is closed. uvicorn times out
    only a keep-alive connection that stays silent (any byte stops that timer), so sockets that never sent a request,
    or dripped one's headers, held every one of `max_connections`, and everyone else, /healthz included, got 503.
    A request whose head has arrived is the request deadline's."""

    head_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        if self.head_timer is not None:
            self.head_timer.cancel()
        super().connection_lost(exc)

    def _arm_head_timer(self) -> None:
        if self.head_timer is not None:
            self.head_timer.cancel()
        self.head_timer = self.loop.call_later(self.timeout_keep_alive, self._head_timeout)

    def _head_timeout(self) -> None:
        self.head_timer = None
        if self.cycle is not None and not self.cycle.response_complete:
            return  # its head arrived: a request in progress
        self.timeout_keep_alive_handler()

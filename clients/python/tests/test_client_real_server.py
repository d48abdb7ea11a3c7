"""Retries against a real HTTP server on 127.0.0.1: `http.server` in a thread, real sockets, real timeouts and sleeps.

The server replays `client_fakes.answer` (the service's wire format) unless its script says otherwise, so the
clients run their whole path: request building, httpx, the retry loop, response decoding.
"""

from __future__ import annotations

import asyncio
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from client_fakes import answer, error

from occupancy_client import AsyncOccupancyClient, OccupancyClient, TransportError

PROXY_VARIABLES = ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy")


class ScriptedServer:
    """Answers the n-th POST with ``script[n](request)`` (an httpx.Response, or None: no answer), then with
    `answer`. `requests` holds every request as it arrived, before it is answered."""

    def __init__(self):
        self.script: list = []
        self.requests: list[httpx.Request] = []
        self.released = threading.Event()
        self._lock = threading.Lock()
        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), self._handler_class())
        self._httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._httpd.server_address[1]}"
        self._thread = threading.Thread(target=self._httpd.serve_forever, args=(0.05,), daemon=True)  # poll, s

    def stall(self, request: httpx.Request) -> None:
        """Never answer: hold the request until the test ends, like an inference that takes too long."""
        self.released.wait(10.0)

    def respond(self, request: httpx.Request) -> httpx.Response | None:
        with self._lock:
            index = len(self.requests)
            self.requests.append(request)
        return self.script[index](request) if index < len(self.script) else answer(request)

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("content-length", 0)))
                request = httpx.Request(
                    "POST", server.url + self.path, headers=list(self.headers.items()), content=body
                )
                response = server.respond(request)
                if response is None:
                    return
                self.send_response(response.status_code)
                for name, value in response.headers.items():
                    self.send_header(name, value)
                self.end_headers()
                self.wfile.write(response.content)

            def log_message(self, format, *args):  # quiet
                pass

        return Handler

    def __enter__(self) -> ScriptedServer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.released.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(5.0)


@pytest.fixture
def server(monkeypatch):
    for name in PROXY_VARIABLES:  # httpx would send 127.0.0.1 through a configured proxy
        monkeypatch.delenv(name, raising=False)
    with ScriptedServer() as s:
        yield s


def occupancy(kind: str, url: str, view, **client_kw):
    """`occupancy(view)` with the blocking or the asyncio client."""
    if kind == "sync":
        with OccupancyClient(url, **client_kw) as client:
            return client.occupancy(view)

    async def go():
        async with AsyncOccupancyClient(url, **client_kw) as client:
            return await client.occupancy(view)

    return asyncio.run(go())


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_503_waits_retry_after_then_succeeds(server, view, kind):
    server.script = [lambda request: error(503, "server", "at capacity", headers={"Retry-After": "1"})]
    start = time.monotonic()
    result = occupancy(kind, server.url, view, retries=2)
    elapsed = time.monotonic() - start
    assert result.grid is not None and result.grid.shape == (6, 5, 4)
    assert len(server.requests) == 2
    assert len({r.headers["x-request-id"] for r in server.requests}) == 1  # the same request, sent again
    assert 1.0 <= elapsed < 1.1 + 1.5  # Retry-After + at most 10 % jitter, plus the exchanges


@pytest.mark.parametrize("kind", ["sync", "async"])
@pytest.mark.parametrize("retry_timeouts,arrived", [(False, 1), (True, 3)])
def test_post_past_the_read_timeout(server, view, kind, retry_timeouts, arrived):
    server.script = [server.stall] * 5
    with pytest.raises(TransportError, match="ReadTimeout") as info:
        occupancy(kind, server.url, view, timeout=0.3, retries=2, backoff=0.05, retry_timeouts=retry_timeouts)
    assert isinstance(info.value.__cause__, httpx.ReadTimeout) and info.value.may_have_reached_server
    assert len(server.requests) == arrived  # 1 by default; retries + 1 with the opt-in

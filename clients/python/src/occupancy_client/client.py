"""`OccupancyClient` (blocking) and `AsyncOccupancyClient` (asyncio): the same methods, the same logic.

Both run the flows of `occupancy_client.core`; they differ only in how a request is sent and how a pause is
waited. See `ClientCore.occupancy_request` for how the body and response variants are chosen.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable, Sequence

import httpx

from occupancy_client.core import MULTIPART_THRESHOLD_BYTES, ClientCore, Flow, Send, Sleep
from occupancy_client.results import ModelInfo, OccupancyResult
from occupancy_client.views import Camera, View

DEFAULT_TIMEOUT = 120.0  # s; a CPU inference of a full grid with visibility takes seconds


def _timeout(timeout) -> httpx.Timeout:
    return timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout, connect=min(10.0, timeout))


class _Options:
    """The keyword arguments both clients take."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None,
        timeout,
        retries: int,
        backoff: float,
        retry_timeouts: bool,
        multipart_threshold: int,
        transport,
        headers: dict | None,
    ):
        self.core = ClientCore(
            base_url,
            api_key=api_key,
            retries=retries,
            backoff=backoff,
            retry_timeouts=retry_timeouts,
            multipart_threshold=multipart_threshold,
        )
        self.http_kwargs = {"timeout": _timeout(timeout), "headers": headers or {}}
        if transport is not None:
            self.http_kwargs["transport"] = transport


class OccupancyClient:
    """Blocking client of the occupancy service.

    :param base_url: e.g. ``http://localhost:8000``.
    :param api_key: sent as ``Authorization: Bearer <key>`` when the server requires one.
    :param timeout: seconds per HTTP request (or an ``httpx.Timeout``).
    :param retries: retries after the first try, only on 503 and on connection errors / timeouts; 4xx and other
        5xx answers are never retried. A 503 waits its Retry-After (at most 60 s) plus a jitter of up to 10 % of
        that, at most 1 s; without Retry-After, and after a connection error, the waits back off exponentially from
        `backoff` seconds (doubling, at most 8 s, each up to 10 % shorter at random). See `RetryPolicy`.
    :param retry_timeouts: also retry a POST (``occupancy``) after a read / write timeout or a connection lost
        once the request was sent, when the server may still be computing it. Off by default: such a retry adds
        load exactly when the server is slow. Connect errors, connect and pool timeouts (the request never left)
        are retried for any method, and GETs (``model``) after timeouts too, whatever this flag says.
    :param transport: an httpx transport (e.g. ``httpx.MockTransport`` in tests).
    Use it as a context manager, or call `close()`.
    """

    def __init__(
        self,
        base_url: str = "http://localhost:8000",
        api_key: str | None = None,
        *,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        retries: int = 3,
        backoff: float = 0.5,
        retry_timeouts: bool = False,
        multipart_threshold: int = MULTIPART_THRESHOLD_BYTES,
        transport: httpx.BaseTransport | None = None,
        headers: dict | None = None,
    ):
        opts = _Options(
            base_url, api_key, timeout, retries, backoff, retry_timeouts, multipart_threshold, transport, headers
        )
        self.core = opts.core
        self._http = httpx.Client(**opts.http_kwargs)
        self._sleep = time.sleep

    def _run(self, flow: Flow):
        try:
            op = next(flow)
            while True:
                if isinstance(op, Sleep):
                    self._sleep(op.seconds)
                    outcome = None
                else:
                    assert isinstance(op, Send)
                    try:
                        outcome = self._http.send(op.request)
                    except httpx.TransportError as e:
                        outcome = e
                op = flow.send(outcome)
        except StopIteration as stop:
            return stop.value

    def occupancy(
        self,
        views: Sequence[View] | View,
        *,
        voxels=True,
        depth: Iterable[Camera] | Camera | None = None,
        points=None,
        mesh: bool = False,
        frame_id: str = "world",
        upload: str = "auto",
        response_format: str = "auto",
        request_id: str | None = None,
    ) -> OccupancyResult:
        """POST /occupancy: encode `views` once and return the requested outputs.

        :param voxels: True (state + alpha), "all" (+ visibility), encoding name(s), a dict or a `Voxels`; None: none.
        :param depth: cameras (`Camera`, or `View`s: their own cameras) to render z-depth maps for.
        :param points: (N, 3) world points to query alpha at.
        :param mesh: also return a marching-cubes mesh as binary PLY bytes.
        """
        return self._run(
            self.core.occupancy_flow(
                views,
                voxels=voxels,
                depth=depth,
                points=points,
                mesh=mesh,
                frame_id=frame_id,
                upload=upload,
                response_format=response_format,
                request_id=request_id,
            )
        )

    def model(self) -> ModelInfo:
        """GET /model: the served model's manifest summary and limits."""
        return self._run(self.core.model_flow())

    def ready(self) -> bool:
        """GET /readyz once: True when the model is loaded and warmed up (False also when unreachable)."""
        return self._run(self.core.probe_flow("readyz"))

    def healthy(self) -> bool:
        """GET /healthz once: True when the process answers."""
        return self._run(self.core.probe_flow("healthz"))

    def wait_until_ready(self, timeout: float = 60.0, interval: float = 0.5) -> bool:
        """Poll /readyz until it answers 200; `TransportError` after `timeout` seconds."""
        return self._run(self.core.wait_flow(timeout, interval))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> OccupancyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncOccupancyClient:
    """The asyncio twin of `OccupancyClient`: the same arguments, the same methods, awaited."""

    def __init__(
        self,
        base_url: str = "http://localhost:8000",
        api_key: str | None = None,
        *,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        retries: int = 3,
        backoff: float = 0.5,
        retry_timeouts: bool = False,
        multipart_threshold: int = MULTIPART_THRESHOLD_BYTES,
        transport: httpx.AsyncBaseTransport | None = None,
        headers: dict | None = None,
    ):
        opts = _Options(
            base_url, api_key, timeout, retries, backoff, retry_timeouts, multipart_threshold, transport, headers
        )
        self.core = opts.core
        self._http = httpx.AsyncClient(**opts.http_kwargs)
        self._sleep = asyncio.sleep

    async def _run(self, flow: Flow):
        try:
            op = next(flow)
            while True:
                if isinstance(op, Sleep):
                    await self._sleep(op.seconds)
                    outcome = None
                else:
                    assert isinstance(op, Send)
                    try:
                        outcome = await self._http.send(op.request)
                    except httpx.TransportError as e:
                        outcome = e
                op = flow.send(outcome)
        except StopIteration as stop:
            return stop.value

    async def occupancy(
        self,
        views: Sequence[View] | View,
        *,
        voxels=True,
        depth: Iterable[Camera] | Camera | None = None,
        points=None,
        mesh: bool = False,
        frame_id: str = "world",
        upload: str = "auto",
        response_format: str = "auto",
        request_id: str | None = None,
    ) -> OccupancyResult:
        """POST /occupancy (see `OccupancyClient.occupancy`)."""
        return await self._run(
            self.core.occupancy_flow(
                views,
                voxels=voxels,
                depth=depth,
                points=points,
                mesh=mesh,
                frame_id=frame_id,
                upload=upload,
                response_format=response_format,
                request_id=request_id,
            )
        )

    async def model(self) -> ModelInfo:
        return await self._run(self.core.model_flow())

    async def ready(self) -> bool:
        return await self._run(self.core.probe_flow("readyz"))

    async def healthy(self) -> bool:
        return await self._run(self.core.probe_flow("healthz"))

    async def wait_until_ready(self, timeout: float = 60.0, interval: float = 0.5) -> bool:
        return await self._run(self.core.wait_flow(timeout, interval))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncOccupancyClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

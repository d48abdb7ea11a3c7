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
from occupancy_client.errors import TransportError
from occupancy_client.results import ModelInfo, OccupancyResult, SceneRef
from occupancy_client.views import Camera, View

CLOSED = "this client is closed (close() or its with block): make a new one"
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
            extra_headers=headers,
        )
        self.http_kwargs = {"timeout": _timeout(timeout)}
        if transport is not None:
            self.http_kwargs["transport"] = transport


class OccupancyClient:
    """Blocking client of the occupancy service.

    :param base_url: e.g. ``http://localhost:8000``.
    :param api_key: sent as ``Authorization: Bearer <key>`` when the server requires one.
    :param timeout: seconds per HTTP request (or an ``httpx.Timeout``).
    :param retries: retries after the first try, only on 503, on 408 (the body did not reach the server in time,
        so nothing was computed) and on connection errors / timeouts; other 4xx and 5xx answers are never retried.
        A 503 waits its Retry-After (at most 60 s) plus a jitter of up to 10 % of that, at most 1 s; without
        Retry-After, and after a connection error, the waits back off exponentially from `backoff` seconds
        (doubling, at most 8 s, each up to 10 % shorter at random). See `RetryPolicy`.
    :param retry_timeouts: also retry a POST (``occupancy``) after a read / write timeout or a connection lost
        once the request was sent, when the server may still be computing it. Off by default: such a retry adds
        load exactly when the server is slow. Connect errors, connect and pool timeouts (the request never left)
        are retried for any method, and GETs (``model``) after timeouts too, whatever this flag says.
    :param transport: an httpx transport (e.g. ``httpx.MockTransport`` in tests).
    :param headers: sent with every request (tracing, routing, a proxy's auth); they cannot replace the protocol's
        own (Accept, Content-Type, the key's Authorization, X-Request-ID).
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
                    if self._http.is_closed:
                        raise TransportError(CLOSED, retryable=False, may_have_reached_server=False)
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
        esdf=None,
        collision=None,
        frame_id: str = "world",
        T_frame_workspace=None,
        pose_refinement=None,
        upload: str = "auto",
        response_format: str = "auto",
        request_id: str | None = None,
    ) -> OccupancyResult:
        """POST /occupancy: encode `views` once and return the requested outputs.

        :param voxels: True (state + alpha), "all" (+ visibility), encoding name(s), a dict or a `Voxels`; None: none.
        :param depth: cameras (`Camera`, or `View`s: their own cameras) to render z-depth maps for.
        :param points: (N, 3) world points to query alpha at.
        :param mesh: also return a marching-cubes mesh as binary PLY bytes.
        :param esdf: a signed distance field (`result.esdf`): True (distance + gradient over the workspace), a dict
            or an `Esdf` (sub-box, voxel size, cap, unknown policy, query points).
        :param collision: spheres to check (`result.collision`): a `Collision`, an (S, 4) array of x, y, z, radius,
            or a (centers (S, 3), radii (S,)) pair.
        :param frame_id, T_frame_workspace: the frame of every pose, point and answer: the model's (``"world"``),
            or yours (e.g. ``"base_link"``) with T_frame_workspace (4, 4), the workspace's pose in it.
        :param pose_refinement: True (prior 2 mm / 0.3 deg) or a dict of position_sigma_m, rotation_sigma_deg and
            table_plane ([a, b, c, d]: the table top a x + b y + c z = d in the request's frame): the server
            refines the source poses from the images first; ``result.cameras[i].pose_refinement`` says what it did.
        """
        return self._run(
            self.core.occupancy_flow(
                views,
                voxels=voxels,
                depth=depth,
                points=points,
                mesh=mesh,
                esdf=esdf,
                collision=collision,
                frame_id=frame_id,
                T_frame_workspace=T_frame_workspace,
                pose_refinement=pose_refinement,
                upload=upload,
                response_format=response_format,
                request_id=request_id,
            )
        )

    def create_scene(
        self,
        views: Sequence[View] | View,
        *,
        frame_id: str = "world",
        T_frame_workspace=None,
        pose_refinement=None,
        upload: str = "auto",
        request_id: str | None = None,
    ) -> SceneHandle:
        """POST /scenes: encode `views` once on the server and cache the scene; query it many times with the
        returned handle (`SceneHandle.query`), which deletes it on leaving a ``with`` block. The scene lives in one
        server instance's memory until `handle.expires_at`; see docs/api.md for load balancers."""
        ref = self._run(
            self.core.scene_flow(
                views,
                frame_id=frame_id,
                T_frame_workspace=T_frame_workspace,
                pose_refinement=pose_refinement,
                upload=upload,
                request_id=request_id,
            )
        )
        return SceneHandle(self, ref)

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
                    if self._http.is_closed:
                        raise TransportError(CLOSED, retryable=False, may_have_reached_server=False)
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
        esdf=None,
        collision=None,
        frame_id: str = "world",
        T_frame_workspace=None,
        pose_refinement=None,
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
                esdf=esdf,
                collision=collision,
                frame_id=frame_id,
                T_frame_workspace=T_frame_workspace,
                pose_refinement=pose_refinement,
                upload=upload,
                response_format=response_format,
                request_id=request_id,
            )
        )

    async def create_scene(
        self,
        views: Sequence[View] | View,
        *,
        frame_id: str = "world",
        T_frame_workspace=None,
        pose_refinement=None,
        upload: str = "auto",
        request_id: str | None = None,
    ) -> AsyncSceneHandle:
        """POST /scenes (see `OccupancyClient.create_scene`); the handle is an async context manager."""
        ref = await self._run(
            self.core.scene_flow(
                views,
                frame_id=frame_id,
                T_frame_workspace=T_frame_workspace,
                pose_refinement=pose_refinement,
                upload=upload,
                request_id=request_id,
            )
        )
        return AsyncSceneHandle(self, ref)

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


class SceneHandle:
    """A scene cached by `OccupancyClient.create_scene`: `query(...)` computes outputs on it without sending or
    encoding the views again; `delete()` frees it (leaving a ``with`` block does, ignoring a scene already gone).
    `ref` holds the server's answer: `scene_id`, `expires_at`, `memory_bytes`, `instance`."""

    def __init__(self, client: OccupancyClient, ref: SceneRef):
        self.client = client
        self.ref = ref

    @property
    def scene_id(self) -> str:
        return self.ref.scene_id

    @property
    def expires_at(self):
        return self.ref.expires_at

    def query(
        self,
        *,
        voxels=None,
        depth: Iterable[Camera] | Camera | None = None,
        points=None,
        mesh: bool = False,
        esdf=None,
        collision=None,
        response_format: str = "auto",
        request_id: str | None = None,
    ) -> OccupancyResult:
        """POST /scenes/{id}/query: the outputs of `OccupancyClient.occupancy` (no voxel grid unless asked), on the
        cached scene. `SceneNotFound` once it expired, was evicted or deleted, or on another instance."""
        return self.client._run(
            self.client.core.scene_query_flow(
                self.ref,
                voxels=voxels,
                depth=depth,
                points=points,
                mesh=mesh,
                esdf=esdf,
                collision=collision,
                response_format=response_format,
                request_id=request_id,
            )
        )

    def delete(self, missing_ok: bool = False) -> bool:
        """DELETE /scenes/{id}: True when deleted; with `missing_ok`, False (not `SceneNotFound`) when already gone."""
        return self.client._run(self.client.core.scene_delete_flow(self.ref, missing_ok=missing_ok))

    def __enter__(self) -> SceneHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.delete(missing_ok=True)


class AsyncSceneHandle:
    """The asyncio twin of `SceneHandle` (``async with``)."""

    def __init__(self, client: AsyncOccupancyClient, ref: SceneRef):
        self.client = client
        self.ref = ref

    @property
    def scene_id(self) -> str:
        return self.ref.scene_id

    @property
    def expires_at(self):
        return self.ref.expires_at

    async def query(self, **kw) -> OccupancyResult:
        """POST /scenes/{id}/query (the keywords of `SceneHandle.query`)."""
        return await self.client._run(self.client.core.scene_query_flow(self.ref, **kw))

    async def delete(self, missing_ok: bool = False) -> bool:
        return await self.client._run(self.client.core.scene_delete_flow(self.ref, missing_ok=missing_ok))

    async def __aenter__(self) -> AsyncSceneHandle:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.delete(missing_ok=True)

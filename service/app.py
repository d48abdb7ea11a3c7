"""The FastAPI application: `create_app(settings)`; `app_from_env` is uvicorn's factory (`occupancy serve`)."""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import os
from contextlib import asynccontextmanager

from fastapi import FastAPI

from occupancy import __version__
from occupancy.model_files import ModelFileError
from occupancy_client.protocol import MAX_VIEWS, MIN_VIEWS
from occupancy_service.engine_adapter import EngineAdapter
from occupancy_service.errors import install_handlers
from occupancy_service.middleware import RequestContextMiddleware
from occupancy_service.openapi import build_openapi
from occupancy_service.routes import router
from occupancy_service.settings import Settings
from occupancy_service.state import ServiceState

log = logging.getLogger("occupancy.service")

# after SIGTERM and uvicorn's drain (graceful_timeout_s), inference threads get this long to see their cancelled
# deadlines; a thread still running then is abandoned and the process exits anyway
THREAD_EXIT_GRACE_S = 2.0

DESCRIPTION = (
    f"World-frame occupancy of a robot workspace from {MIN_VIEWS}..{MAX_VIEWS} posed RGB views.\n"
    + """
* Frames and units follow the project's conventions: world frame (x forward, y left, z up, metres), OpenCV optical
  camera frame, `T_world_cam` maps camera to world coordinates, 3x3 / 4x4 matrices are row-major nested lists.
* Arrays come as `{"dtype", "shape", "data"}` with `data` the base64 of little-endian C-order bytes, or, with
  `Accept: application/x-npz`, as one .npz file.
* Errors: 422 names the offending field (`views[2].T_world_cam`), 401 missing or wrong key (when one is set), 408 body
  not received in time, 413 body too large, 415 unsupported Content-Type, 503 + `Retry-After` at capacity, not
  ready, or past the request deadline (`request_timeout_s`). Every answer carries `X-Request-ID`.
* The model represents only what differs from the empty scene: the table itself is not occupied.
"""
)


@asynccontextmanager
async def lifespan(app: FastAPI):
    state: ServiceState = app.state.service
    try:
        EngineAdapter.verify(state.settings.model_dir, state.settings.onnx_precision)
    except ModelFileError as e:
        log.error(
            "refusing to start: corrupted or missing model file", extra={"fields": {"file": e.path, "problem": str(e)}}
        )
        raise
    if state.api_key is None and not is_loopback(state.settings.host):
        log.warning(
            "serving without an API key on a non-loopback address: anyone who reaches it can use it; set "
            "OCCUPANCY_API_KEY or OCCUPANCY_API_KEY_FILE",
            extra={"fields": {"host": state.settings.host}},
        )
    loader = asyncio.create_task(state.load())
    try:
        yield
    finally:
        if not loader.done():
            await asyncio.wait([loader])
        if not state.limiter.shutdown(THREAD_EXIT_GRACE_S):
            log.error(
                "an inference thread is still running after the shutdown grace; exiting without it",
                extra={"fields": {"busy_s": round(state.limiter.oldest_busy_s(), 1)}},
            )
            logging.shutdown()
            os._exit(1)
        if state.load_failed:  # the server stopped itself (`ServiceState.load`): a failure, whatever the signal
            logging.shutdown()
            os._exit(1)


def is_loopback(host: str) -> bool:
    """Whether a bind address only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings.from_env()
    state = ServiceState(settings)
    app = FastAPI(
        title="workspace-occupancy",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": "inference", "description": "occupancy, depth, queries, mesh"},
            {"name": "scenes", "description": "encode once, query many: cached scenes on one instance"},
            {"name": "model", "description": "the served model and limits"},
            {"name": "health", "description": "liveness, readiness, metrics"},
        ],
    )
    app.state.service = state
    install_handlers(app)
    app.include_router(router)
    app.add_middleware(
        RequestContextMiddleware,
        metrics=state.metrics,
        max_body_bytes=settings.max_body_bytes,
        instance_id=state.instance_id,
    )
    app.openapi = lambda: build_openapi(app)
    return app


def app_from_env() -> FastAPI:
    return create_app(Settings.from_env())

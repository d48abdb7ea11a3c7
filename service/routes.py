"""HTTP routes: parse and authenticate, hand validated models to the engine adapter, send what it returns."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
import time
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse, Response

from occupancy.deadline import Deadline, DeadlineExceeded
from occupancy.limits import EngineLimits
from occupancy_client.protocol import MAX_VIEWS, MIN_VIEWS
from occupancy_service.engine_adapter import InputError, PreparedRequest
from occupancy_service.errors import ApiError, request_id_of, validation_items
from occupancy_service.limiter import AtCapacity, Ticket
from occupancy_service.responses import NPZ_MEDIA_TYPE, render_json, render_npz, wants_npz
from occupancy_service.schemas import (
    JSON_MAX_ARRAYS,
    JSON_MAX_COLONS,
    JSON_MAX_COMMAS,
    ErrorResponse,
    HealthResponse,
    ModelInfo,
    OccupancyMultipartRequest,
    OccupancyRequest,
    OccupancyResponse,
    SceneMultipartRequest,
    SceneQueryRequest,
    SceneRequest,
    SceneResponse,
)
from occupancy_service.state import ServiceState

log = logging.getLogger("occupancy.service")
router = APIRouter()
bearer = HTTPBearer(
    auto_error=False,
    description="`Authorization: Bearer <key>`; enforced on /occupancy, /scenes, /model and /metrics only when the "
    "server has a key (OCCUPANCY_API_KEY or OCCUPANCY_API_KEY_FILE)",
)

JSON_TYPES = ("application/json",)
MULTIPART_TYPES = ("multipart/form-data",)


def service(request: Request) -> ServiceState:
    return request.app.state.service


async def require_api_key(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    keys = service(request).api_keys
    request.state.key_owner = None
    if not keys:
        return
    given = creds.credentials if creds is not None and creds.scheme.lower() == "bearer" else None
    matched = None
    if given is not None:
        for key in keys:  # every key compared, in constant time each
            if hmac.compare_digest(given.encode("utf-8", "replace"), key.encode("utf-8")):
                matched = key
    if matched is not None:
        request.state.key_owner = hashlib.sha256(matched.encode("utf-8")).hexdigest()
    else:
        raise ApiError(
            401,
            "Authorization",
            "missing or wrong API key; send `Authorization: Bearer <key>`",
            "unauthorized",
            {"WWW-Authenticate": "Bearer"},
        )


# the headers every answer of these statuses carries (documented in the OpenAPI document)
RETRY_AFTER = {
    "headers": {
        "Retry-After": {
            "description": "seconds to wait before retrying",
            "required": True,
            "schema": {"type": "integer"},
        }
    }
}
ERROR_HEADERS = {
    401: {"headers": {"WWW-Authenticate": {"description": "`Bearer`", "required": True, "schema": {"type": "string"}}}},
    503: RETRY_AFTER,
}


def _errors(*codes: int) -> dict:
    text = {
        401: "missing or wrong API key (only when the server has one)",
        408: "the body did not arrive within the request deadline",
        413: "body over the size limit",
        415: "unsupported Content-Type",
        422: "invalid input; `detail` names each offending field",
        500: "server fault (never caused by client input); the request id is in the log",
        503: "at capacity, not ready yet, or past the request deadline (`request_timeout_s`); retry after "
        "`Retry-After` seconds",
    }
    return {c: {"model": ErrorResponse, "description": text[c], **ERROR_HEADERS.get(c, {})} for c in codes}


def _multipart_schema() -> dict:
    props = {"request": {"$ref": "#/components/schemas/OccupancyMultipartRequest"}}
    for i in range(MAX_VIEWS):
        props[f"image_{i}"] = {
            "type": "string",
            "format": "binary",
            "description": f"PNG or JPEG of views[{i}] (a file part); only for i < len(views)",
        }
    return {"type": "object", "required": ["request", "image_0"], "properties": props}


def _multipart_encoding() -> dict:
    images = {f"image_{i}": {"contentType": "image/png, image/jpeg"} for i in range(MAX_VIEWS)}
    return {"request": {"contentType": "application/json"}, **images}


OCCUPANCY_BODY = {
    "requestBody": {
        "required": True,
        "description": "JSON, or multipart/form-data with one JSON part `request` (views without `image`) and one "
        "file part per view, `image_0`, `image_1`, ... in the order of `views`.",
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/OccupancyRequest"}},
            "multipart/form-data": {
                "schema": _multipart_schema(),
                "encoding": _multipart_encoding(),
            },
        },
    }
}


@router.get(
    "/healthz",
    response_model=HealthResponse,
    tags=["health"],
    summary="Liveness: 200 while the process can serve; 503 while a compute slot is stuck past liveness_timeout_s",
    responses={503: {"model": HealthResponse, "description": "stuck: restart the process"}},
)
async def healthz(request: Request):
    svc = service(request)
    reason = svc.liveness()
    svc.log_health("liveness", reason)
    if reason:
        return JSONResponse({"status": "unhealthy"}, status_code=503)
    return HealthResponse(status="alive")


@router.get(
    "/readyz",
    response_model=HealthResponse,
    tags=["health"],
    summary="Readiness: 200 once the model is loaded, verified and warmed up, and while no compute slot is stuck",
    responses={
        503: {"model": HealthResponse, "description": "not ready (the reason is in the server log)", **RETRY_AFTER}
    },
)
async def readyz(request: Request):
    svc = service(request)
    reason = svc.readiness()
    svc.log_health("readiness", reason)
    if reason is None:
        return HealthResponse(status="ready")
    return JSONResponse({"status": "not ready"}, status_code=503, headers={"Retry-After": str(svc.retry_after)})


@router.get(
    "/model",
    response_model=ModelInfo,
    tags=["model"],
    summary="The served model's manifest, the enforced limits, precision and threads",
    dependencies=[Depends(require_api_key)],
    responses=_errors(401, 503),
)
async def model(request: Request):
    svc = service(request)
    if not svc.ready:
        raise _not_ready(svc)
    return JSONResponse({**svc.adapter.model_info(), "limits": svc.settings.limits_dict()})


@router.get(
    "/metrics",
    tags=["health"],
    summary="Prometheus metrics (text exposition format)",
    dependencies=[Depends(require_api_key)],
    responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "metrics"},
        **_errors(401),
    },
)
async def metrics(request: Request):
    svc = service(request)
    svc.metrics.inferences_running.set(svc.limiter.running)
    svc.metrics.inferences_waiting.set(svc.limiter.waiting)
    body, content_type = svc.metrics.render()
    return Response(body, media_type=content_type)


def _not_ready(svc: ServiceState) -> ApiError:
    return ApiError(503, "server", "not ready; retry later", "not_ready", {"Retry-After": str(svc.retry_after)})


def _at_capacity(svc: ServiceState) -> ApiError:
    lim = svc.limiter
    return ApiError(
        503,
        "server",
        f"at capacity: all {lim.concurrency + lim.queue} admission tickets ({lim.concurrency} to compute, {lim.queue} "
        "to wait) are held by requests; retry later",
        "at_capacity",
        {"Retry-After": str(svc.retry_after)},
    )


def _past_deadline(svc: ServiceState, e: DeadlineExceeded) -> ApiError:
    what = "the server is shutting down" if e.cancelled else f"past the deadline of {svc.settings.request_timeout_s} s"
    return ApiError(
        503, "server", f"{what} (at {e.stage}); retry later", "deadline", {"Retry-After": str(svc.retry_after)}
    )


async def _within(awaitable, deadline: Deadline, what: str):
    """Await `awaitable` until `deadline`; 408 naming `what` when it has not finished by then."""
    try:
        return await asyncio.wait_for(awaitable, deadline.remaining())
    except TimeoutError:
        raise ApiError(
            408, "body", f"{what} did not arrive within the request deadline", "timeout", {"Connection": "close"}
        ) from None


@router.post(
    "/occupancy",
    tags=["inference"],
    summary="Occupancy, depth, point queries, a mesh, a distance field and sphere clearances from "
    f"{MIN_VIEWS}..{MAX_VIEWS} views",
    description="Encodes the views once, then computes the requested outputs. Arrays come in the array form "
    "`{dtype, shape, data}` (base64 of little-endian C-order bytes); send `Accept: application/x-npz` for the same "
    "arrays as one .npz (keys voxels_state, voxels_alpha, voxels_visibility, voxels_occupied_points, "
    "voxels_occupied_points_pc2, voxels_octomap_bt, depth_<j>, depth_<j>_rgb, points_alpha, points_inside, "
    "mesh_ply, esdf_distance, esdf_gradient, esdf_points_distance, esdf_points_gradient, esdf_points_inside, "
    "collision_clearance, collision_flag, collision_inside, and `meta`, a JSON string with everything else).",
    response_model=OccupancyResponse,
    responses={
        200: {
            "content": {NPZ_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
            "description": "the outputs",
        },
        **_errors(401, 408, 413, 415, 422, 500, 503),
    },
    dependencies=[Depends(require_api_key)],
    openapi_extra=OCCUPANCY_BODY,
)
async def occupancy(request: Request):
    svc, deadline, t_arrival = _arrival(request)
    media = _media_type(request, JSON_TYPES + MULTIPART_TYPES)
    _check_ready(svc)
    return await _admitted(svc, lambda ticket: _occupancy(request, svc, ticket, deadline, media, t_arrival))


def _arrival(request: Request) -> tuple[ServiceState, Deadline, float]:
    """The service, the request's deadline (from now) and its arrival time (perf_counter s)."""
    svc = service(request)
    return (
        svc,
        svc.limiter.deadline(svc.settings.request_timeout_s),
        request.scope.get("state", {}).get("t0", time.perf_counter()),
    )


def _media_type(request: Request, allowed: tuple[str, ...]) -> str:
    """The request's media type, or 415 naming the allowed ones."""
    media = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    if media not in allowed:
        raise ApiError(
            415, "Content-Type", f"must be {' or '.join(allowed)}, got {media or 'none'!r}", "unsupported_media_type"
        )
    return media


def _check_ready(svc: ServiceState) -> None:
    if not svc.ready:
        raise _not_ready(svc)


async def _admitted(svc: ServiceState, handler):
    """Take an admission ticket before any of the body is read (503 at capacity), run `handler(ticket)` holding it,
    and answer a passed deadline with 503."""
    try:
        ticket = svc.limiter.admit()
    except AtCapacity:
        raise _at_capacity(svc) from None
    with ticket:
        try:
            return await handler(ticket)
        except DeadlineExceeded as e:
            raise _past_deadline(svc, e) from None


def parse_json_body(model, body: bytes | str, loc: str):
    """model.model_validate_json(body), after counting its arrays ("["), commas and colons against the schema's
    JSON_MAX_ARRAYS, JSON_MAX_COMMAS and JSON_MAX_COLONS. The parser builds every list in full before a length
    rule can refuse it (a 30 MiB body of 4M nested points took 13 s and 1.7 GB to be refused), and each unknown
    key is an error of its own; with the counts, no body costs more to refuse than the largest one the schema
    accepts, and a body within them gets the schema's own error, naming its field (the lists stop at their
    first bad item: `fail_fast`). ApiError 422 at `loc` over the counts, the validation error's otherwise."""
    data = body.encode("utf-8") if isinstance(body, str) else body
    lists = (
        f"({EngineLimits.max_points} nested points in all and {EngineLimits.max_spheres} spheres); send large point "
        "sets in the array form"
    )
    counts = (
        (data.count(b"["), JSON_MAX_ARRAYS, "JSON arrays", lists),
        (data.count(b","), JSON_MAX_COMMAS, "commas", lists),
        (
            data.count(b":"),
            JSON_MAX_COLONS,
            "colons",
            f"(object keys: two per sphere, {EngineLimits.max_spheres} spheres)",
        ),
    )
    for count, limit, what, why in counts:
        if count > limit:
            raise ApiError(422, loc, f"holds {count} {what}, over the limit of {limit} {why}", "invalid_input")
    try:
        return model.model_validate_json(data)
    except ValidationError as e:
        raise _validation(e, loc) from None


async def _read_views(request: Request, svc: ServiceState, deadline: Deadline, media, json_model, multipart_model):
    """The request model and, for multipart, the image bytes per view (None for JSON)."""
    if media in JSON_TYPES:
        body = await _within(request.body(), deadline, "the request body")
        # off the event loop: a big body takes a while to validate, /healthz must not wait for it
        return await run_in_threadpool(parse_json_body, json_model, body, "body"), None
    return await _within(_parse_multipart(request, svc, multipart_model), deadline, "the multipart body")


async def _occupancy(request: Request, svc: ServiceState, ticket: Ticket, deadline: Deadline, media, t_arrival):
    t0 = time.perf_counter()
    req, images = await _read_views(request, svc, deadline, media, OccupancyRequest, OccupancyMultipartRequest)
    parse_ms = 1000.0 * (time.perf_counter() - t0)
    prepared = await run_in_threadpool(svc.adapter.prepare, req, images)
    del req, images
    return await _compute_and_answer(
        request, svc, ticket, deadline, lambda: svc.adapter.run(prepared, deadline), parse_ms, t_arrival, "inference"
    )


async def _compute_and_answer(
    request: Request, svc: ServiceState, ticket: Ticket, deadline: Deadline, compute, parse_ms, t_arrival, what: str
) -> Response:
    """Run `compute()` (-> InferenceResult) in the ticket's compute slot, render it as JSON or npz (the `Accept`
    header) with the stage timings, and answer it; an unexpected error is a 500 naming the request id."""
    request_id = request_id_of(request)
    npz = wants_npz(request.headers.get("accept"))
    model_ref = svc.model_ref
    t_queued = time.perf_counter()

    def job():
        t_start = time.perf_counter()
        result = compute()
        result.timing_ms["parse"] = parse_ms
        result.timing_ms["queue"] = 1000.0 * (t_start - t_queued)
        result.timing_ms["total"] = 1000.0 * (time.perf_counter() - t_arrival)
        return result, (render_npz if npz else render_json)(result, request_id, model_ref)

    try:
        result, payload = await ticket.run(job, deadline)
    except (InputError, DeadlineExceeded):
        raise
    except Exception:
        log.exception(f"{what} failed", extra={"fields": {"request_id": request_id}})
        raise ApiError(500, "server", "internal error; the request id is in the server log", "internal") from None
    request.scope["state"]["timing_ms"] = result.timing_ms
    svc.metrics.observe_stages(result.timing_ms)
    if npz:
        return Response(
            payload,
            media_type=NPZ_MEDIA_TYPE,
            headers={"Content-Disposition": f'attachment; filename="occupancy-{request_id}.npz"'},
        )
    return Response(payload, media_type="application/json")


def _validation(e: ValidationError, where: str) -> ApiError:
    items = validation_items(e)
    items = [(where if f == "body" else f, p) for f, p in items]
    err = ApiError(422, items[0][0], items[0][1], "invalid_input")
    err.errors = items
    return err


async def _parse_multipart(request: Request, svc: ServiceState, model=OccupancyMultipartRequest):
    limit = svc.settings.max_body_bytes
    try:
        form = await request.form(max_files=MAX_VIEWS + 1, max_fields=MAX_VIEWS + 2, max_part_size=limit)
    except StarletteHTTPException as e:
        raise ApiError(422, "body", f"malformed multipart/form-data ({e.detail})", "invalid_input") from None
    try:
        parts = {}
        for name, value in form.multi_items():
            if name in parts:
                raise ApiError(422, name, "part given more than once", "invalid_input")
            parts[name] = value
        if "request" not in parts:
            raise ApiError(422, "request", "missing: the JSON part describing the views", "invalid_input")
        raw = parts.pop("request")
        text = await raw.read() if isinstance(raw, UploadFile) else raw.encode("utf-8")
        req = await run_in_threadpool(parse_json_body, model, text, "request")
        images = []
        for i in range(len(req.views)):
            part = parts.pop(f"image_{i}", None)
            if part is None:
                raise ApiError(422, f"image_{i}", f"missing: the image of views[{i}]", "invalid_input")
            if not isinstance(part, UploadFile):
                raise ApiError(
                    422, f"image_{i}", "must be a file part (with a filename), not a text field", "invalid_input"
                )
            images.append(await part.read())
        if parts:
            name = sorted(parts)[0]
            raise ApiError(
                422,
                name,
                f"unexpected part (the request has {len(req.views)} views: image_0..image_{len(req.views) - 1})",
                "invalid_input",
            )
        return req, images
    finally:
        await form.close()


# ---------------------------------------------------------------- scenes: encode once, query many

SCENE_BODY = {
    "requestBody": {
        "required": True,
        "description": "The views of POST /occupancy without `outputs`: JSON, or multipart/form-data with one JSON "
        "part `request` and one file part per view, `image_0`, `image_1`, ...",
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/SceneRequest"}},
            "multipart/form-data": {
                "schema": {
                    **_multipart_schema(),
                    "properties": {
                        **_multipart_schema()["properties"],
                        "request": {"$ref": "#/components/schemas/SceneMultipartRequest"},
                    },
                },
                "encoding": _multipart_encoding(),
            },
        },
    }
}
SCENE_ID_PATH = {
    "parameters": [
        {
            "name": "scene_id",
            "in": "path",
            "required": True,
            "description": "the id POST /scenes returned",
            "schema": {"type": "string", "maxLength": 64},
        }
    ]
}
SCENE_NOT_FOUND = {
    404: {
        "model": ErrorResponse,
        "description": "unknown scene id: never created, expired, deleted, evicted, another API key's, or held by "
        "another instance (scenes live in one instance's memory: keep the client on the instance named by "
        "X-Occupancy-Instance)",
    }
}


def _scene_not_found(svc: ServiceState, scene_id: str) -> ApiError:
    return ApiError(
        404,
        "scene_id",
        f"unknown scene {scene_id[:64]!r} on instance {svc.instance_id!r}: it expired, was deleted or evicted, "
        "belongs to another API key, or lives on another instance (scenes live in one instance's memory; send "
        "scene requests to the instance named by the X-Occupancy-Instance response header, or create the scene "
        "again)",
        "scene_not_found",
    )


@router.post(
    "/scenes",
    tags=["scenes"],
    status_code=201,
    summary=f"Encode {MIN_VIEWS}..{MAX_VIEWS} views once and cache the scene for many queries",
    description="Encodes the views (the same body as POST /occupancy, without `outputs`) and caches the neural "
    "volume on this instance until `expires_at`. Bounded by `max_scenes`, `max_scene_memory_bytes` and `scene_ttl_s`"
    ": a new scene evicts the least recently used ones; a scene that alone would pass the memory bound is refused "
    "(422 naming `views`).",
    response_model=SceneResponse,
    responses={201: {"description": "the cached scene"}, **_errors(401, 408, 413, 415, 422, 500, 503)},
    dependencies=[Depends(require_api_key)],
    openapi_extra=SCENE_BODY,
)
async def create_scene(request: Request):
    svc, deadline, t_arrival = _arrival(request)
    media = _media_type(request, JSON_TYPES + MULTIPART_TYPES)
    _check_ready(svc)
    return await _admitted(svc, lambda ticket: _create_scene(request, svc, ticket, deadline, media, t_arrival))


async def _create_scene(request: Request, svc: ServiceState, ticket: Ticket, deadline: Deadline, media, t_arrival):
    t0 = time.perf_counter()
    req, images = await _read_views(request, svc, deadline, media, SceneRequest, SceneMultipartRequest)
    parse_ms = 1000.0 * (time.perf_counter() - t0)
    prepared = await run_in_threadpool(svc.adapter.prepare_views, req, images)
    del req, images
    estimate = svc.adapter.scene_nbytes_estimate(len(prepared.views))
    if not svc.scenes.fits(estimate):
        raise ApiError(
            422,
            "views",
            f"the scene would hold {estimate} bytes (volume and {len(prepared.views)} views), over the limit of "
            f"{svc.settings.max_scene_memory_bytes} bytes (max_scene_memory_bytes) or max_scenes is 0",
            "invalid_input",
        )
    request_id = request_id_of(request)

    def job():
        scene, timing = svc.adapter.encode(prepared, deadline)
        timing["parse"] = parse_ms
        return scene, timing

    try:
        scene, timing = await ticket.run(job, deadline)
    except (InputError, DeadlineExceeded):
        raise
    except Exception:
        log.exception("scene encoding failed", extra={"fields": {"request_id": request_id}})
        raise ApiError(500, "server", "internal error; the request id is in the server log", "internal") from None
    cameras = svc.adapter.echoes(prepared, scene)
    entry = svc.scenes.add(request.state.key_owner, scene, prepared.frame, cameras, svc.adapter.scene_nbytes(scene))
    timing["total"] = 1000.0 * (time.perf_counter() - t_arrival)
    request.scope["state"]["timing_ms"] = timing
    svc.metrics.observe_stages(timing)
    body = {
        "scene_id": entry.scene_id,
        "expires_at": entry.expires_at,
        "ttl_s": svc.scenes.ttl_s,
        "memory_bytes": entry.base_bytes,
        "instance": svc.instance_id,
        "frame_id": prepared.frame_id,
        "T_frame_workspace": None if prepared.frame.is_identity else prepared.frame.T_frame_workspace.tolist(),
        "model": svc.model_ref,
        "cameras": cameras,
        "timing_ms": {k: round(float(v), 3) for k, v in timing.items()},
    }
    return JSONResponse(body, status_code=201, headers={"Location": f"/scenes/{entry.scene_id}"})


@router.post(
    "/scenes/{scene_id}/query",
    tags=["scenes"],
    summary="Outputs (voxels, depth, points, mesh, esdf, collision) computed on a cached scene",
    description="Answers like POST /occupancy (JSON, or `Accept: application/x-npz`), without encoding again. "
    "Queries on one scene run one at a time; each takes an admission ticket and has the request deadline.",
    response_model=OccupancyResponse,
    responses={
        200: {
            "content": {NPZ_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
            "description": "the outputs",
        },
        **_errors(401, 408, 413, 415, 422, 500, 503),
        **SCENE_NOT_FOUND,
    },
    dependencies=[Depends(require_api_key)],
    openapi_extra={
        **SCENE_ID_PATH,
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/SceneQueryRequest"}}},
        },
    },
)
async def query_scene(request: Request, scene_id: str):
    svc, deadline, t_arrival = _arrival(request)
    _media_type(request, JSON_TYPES)
    _check_ready(svc)
    entry = svc.scenes.get(scene_id, request.state.key_owner)
    if entry is None:
        raise _scene_not_found(svc, scene_id)
    return await _admitted(svc, lambda ticket: _query_scene(request, svc, ticket, deadline, entry, t_arrival))


async def _query_scene(request: Request, svc: ServiceState, ticket: Ticket, deadline: Deadline, entry, t_arrival):
    t0 = time.perf_counter()
    body = await _within(request.body(), deadline, "the request body")
    req = await run_in_threadpool(parse_json_body, SceneQueryRequest, body, "body")
    del body
    parse_ms = 1000.0 * (time.perf_counter() - t0)
    adapter = svc.adapter
    prepared = await run_in_threadpool(
        adapter.prepare_outputs, req.outputs, PreparedRequest(entry.frame.frame_id, [], frame=entry.frame)
    )
    del req

    def compute():
        if not entry.lock.acquire(timeout=max(deadline.remaining(), 0.0)):  # a query on this scene still runs
            raise DeadlineExceeded("scene_lock")
        try:
            return adapter.query(entry.scene, prepared, entry.cameras, deadline)
        finally:  # what the query cached counts, whether it answered or not (a deadline after its first field)
            if not svc.scenes.account(entry, adapter.scene_cache_nbytes(entry.scene)):
                adapter.drop_scene_cache(entry.scene)  # its grids alone would pass the memory bound
            entry.lock.release()

    return await _compute_and_answer(request, svc, ticket, deadline, compute, parse_ms, t_arrival, "scene query")


@router.delete(
    "/scenes/{scene_id}",
    tags=["scenes"],
    status_code=204,
    summary="Drop a cached scene and its memory",
    responses={204: {"description": "deleted"}, **_errors(401), **SCENE_NOT_FOUND},
    dependencies=[Depends(require_api_key)],
    openapi_extra=SCENE_ID_PATH,
)
async def delete_scene(request: Request, scene_id: str):
    svc = service(request)
    if not svc.scenes.delete(scene_id, request.state.key_owner):
        raise _scene_not_found(svc, scene_id)
    return Response(status_code=204)

"""The OpenAPI document: FastAPI's, plus the request models that the /occupancy and /scenes routes parse themselves
(JSON and multipart share one set of models); every `$ref` in it must resolve."""

from __future__ import annotations

import json
import re

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from occupancy_service.middleware import REQUEST_ID_PATTERN
from occupancy_service.schemas import (
    OccupancyMultipartRequest,
    OccupancyRequest,
    SceneMultipartRequest,
    SceneQueryRequest,
    SceneRequest,
)

# request bodies the routes parse themselves (their openapi_extra refers to these by name)
SELF_PARSED = (OccupancyRequest, OccupancyMultipartRequest, SceneRequest, SceneMultipartRequest, SceneQueryRequest)


def build_openapi(app: FastAPI) -> dict:
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes, tags=app.openapi_tags
    )
    _, defs = models_json_schema([(m, "validation") for m in SELF_PARSED], ref_template="#/components/schemas/{model}")
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, sub in defs.get("$defs", {}).items():
        if name in components and components[name] != sub:
            raise RuntimeError(f"OpenAPI schema name clash: {name}")
        components[name] = sub
    schema["components"]["schemas"] = dict(sorted(components.items()))
    _optional_security(schema)
    _request_id_header(schema)
    check_refs(schema)
    app.openapi_schema = schema
    return schema


def openapi_json(app: FastAPI) -> str:
    """The app's document as committed to openapi/openapi.json (stable key order, trailing newline); the committed
    one is that of `create_app(Settings())`."""
    return json.dumps(app.openapi(), indent=2, ensure_ascii=False) + "\n"


def _optional_security(schema: dict) -> None:
    """The bearer key is required only when the server has one: each secured operation also allows no security
    (`{}`), so one document describes servers with and without a key."""
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            security = operation.get("security")
            if security and {} not in security:
                operation["security"] = [*security, {}]


REQUEST_ID_HEADER = {
    "description": "the request id: the client's `X-Request-ID` when it is 1..128 of `A-Za-z0-9._:-`, else a new one; "
    "the server log's request lines carry it",
    "required": True,
    "schema": {"type": "string", "pattern": REQUEST_ID_PATTERN.pattern},
}


def _request_id_header(schema: dict) -> None:
    """Every answer carries `X-Request-ID` (service/middleware.py): declared once, referenced by every response."""
    schema["components"]["headers"] = {"X-Request-ID": REQUEST_ID_HEADER}
    ref = {"$ref": "#/components/headers/X-Request-ID"}
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for response in operation.get("responses", {}).values():
                response.setdefault("headers", {})["X-Request-ID"] = ref


def check_refs(schema: dict) -> None:
    """RuntimeError naming each `$ref` that points at nothing (a route's openapi_extra naming an unlisted model)."""
    text = json.dumps(schema)
    missing = sorted(
        ref
        for ref in set(re.findall(r'"\$ref": "#/components/(\w+)/([^"]+)"', text))
        if ref[1] not in schema["components"].get(ref[0], {})
    )
    if missing:
        raise RuntimeError(f"OpenAPI $ref to nothing: {['/'.join(m) for m in missing]}")

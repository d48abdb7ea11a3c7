"""The OpenAPI document: FastAPI's, plus the request models that the /occupancy route parses itself
(JSON and multipart share one set of models)."""

from __future__ import annotations

import json

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from service.schemas import OccupancyMultipartRequest, OccupancyRequest


def build_openapi(app: FastAPI) -> dict:
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes, tags=app.openapi_tags
    )
    _, defs = models_json_schema(
        [(OccupancyRequest, "validation"), (OccupancyMultipartRequest, "validation")],
        ref_template="#/components/schemas/{model}",
    )
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, sub in defs.get("$defs", {}).items():
        if name in components and components[name] != sub:
            raise RuntimeError(f"OpenAPI schema name clash: {name}")
        components[name] = sub
    schema["components"]["schemas"] = dict(sorted(components.items()))
    _optional_security(schema)
    app.openapi_schema = schema
    return schema


def openapi_json(app: FastAPI | None = None) -> str:
    """The document as committed to openapi/openapi.json (stable key order, trailing newline)."""
    if app is None:
        from service.app import create_app
        from service.settings import Settings

        app = create_app(Settings())
    return json.dumps(app.openapi(), indent=2, ensure_ascii=False) + "\n"


def _optional_security(schema: dict) -> None:
    """The bearer key is required only when the server has one: each secured operation also allows no security
    (`{}`), so one document describes servers with and without a key."""
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            security = operation.get("security")
            if security and {} not in security:
                operation["security"] = [*security, {}]

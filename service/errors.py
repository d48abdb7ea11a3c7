"""One error format for every non-2xx answer: {"detail": [{"field": ..., "problem": ...}], "request_id": ...}."""

from __future__ import annotations

import json
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from occupancy_client.protocol import field_path
from occupancy_service.engine_adapter import InputError

log = logging.getLogger("occupancy.service")

# Tags of tagged unions (see schemas.Points): not fields, so they are left out of error paths.
_UNION_TAGS = {"nested_list", "array_form"}


class ApiError(Exception):
    """An HTTP error with the offending field; `reason` labels the rejection metric."""

    def __init__(self, status: int, field_name: str, problem: str, reason: str, headers: dict | None = None):
        super().__init__(f"{status} {field_name}: {problem}")
        self.status = status
        self.errors = [(field_name, problem)]
        self.reason = reason
        self.headers = headers or {}


def format_loc(loc) -> str:
    """A pydantic error location as the API's field path (`field_path`): ('views', 2, 'T_world_cam', 0) ->
    'views[2].T_world_cam[0]'; union tags are dropped, and an empty path is the body."""
    return field_path(part for part in loc if part not in _UNION_TAGS) or "body"


MAX_LISTED_PROBLEMS = 20  # problems an answer lists; past them one item counts the rest


def validation_items(exc: ValidationError | RequestValidationError, prefix: str = "") -> list[tuple[str, str]]:
    """(field, problem) of the first MAX_LISTED_PROBLEMS errors of `exc`, then one ("body", "... more") item for the
    rest, if any: an answer's size does not grow with the body's (a list of a million malformed points)."""
    errors = exc.errors(include_url=False, include_input=False) if isinstance(exc, ValidationError) else exc.errors()
    items = []
    for e in errors[:MAX_LISTED_PROBLEMS]:
        loc = tuple(e.get("loc", ()))
        if loc and loc[0] in ("body",) and isinstance(exc, RequestValidationError):
            loc = loc[1:]
        path = format_loc(loc)
        if prefix:
            path = prefix if path == "body" else f"{prefix}.{path}"
        msg = e.get("msg", "invalid")
        if e.get("type") == "json_invalid":
            msg = f"is not valid JSON ({e.get('ctx', {}).get('error', msg)})"
        items.append((path, msg))
    if len(errors) > MAX_LISTED_PROBLEMS:
        items.append((prefix or "body", f"{len(errors) - MAX_LISTED_PROBLEMS} more problems not listed"))
    return items


def request_id_of(request: Request) -> str:
    return getattr(request.state, "request_id", "") or ""


def error_response(
    request_id: str,
    status: int,
    items: list[tuple[str, str]],
    headers: dict | None = None,
    reason: str | None = None,
    scope: dict | None = None,
) -> Response:
    body = {"detail": [{"field": f, "problem": p} for f, p in items], "request_id": request_id}
    if scope is not None:
        state = scope.setdefault("state", {})
        state["error"] = items[0] if items else None
        if reason:
            state["reject_reason"] = reason
    return Response(json.dumps(body), status_code=status, media_type="application/json", headers=headers)


def install_handlers(app: FastAPI) -> None:
    async def api_error(request: Request, exc: ApiError):
        return error_response(request_id_of(request), exc.status, exc.errors, exc.headers, exc.reason, request.scope)

    async def input_error(request: Request, exc: InputError):
        return error_response(request_id_of(request), 422, exc.errors, reason="invalid_input", scope=request.scope)

    async def pydantic_error(request: Request, exc: ValidationError | RequestValidationError):
        return error_response(
            request_id_of(request), 422, validation_items(exc), reason="invalid_input", scope=request.scope
        )

    async def http_error(request: Request, exc: StarletteHTTPException):
        items = [("path" if exc.status_code in (404, 405) else "request", str(exc.detail))]
        return error_response(
            request_id_of(request), exc.status_code, items, getattr(exc, "headers", None), scope=request.scope
        )

    app.add_exception_handler(ApiError, api_error)
    app.add_exception_handler(InputError, input_error)
    app.add_exception_handler(ValidationError, pydantic_error)
    app.add_exception_handler(RequestValidationError, pydantic_error)
    app.add_exception_handler(StarletteHTTPException, http_error)

"""The outermost ASGI layer: request id, body-size limit while streaming, metrics, one JSON log line per request,
and the last-resort 500 (with the request id; the traceback goes to the log)."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid

from starlette.requests import ClientDisconnect

from occupancy_service.errors import ApiError
from occupancy_service.metrics import REJECT_REASONS, ServiceMetrics

access_log = logging.getLogger("occupancy.access")
error_log = logging.getLogger("occupancy.service")

REQUEST_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
CLIENT_CLOSED = 499  # the status logged and counted for a request whose client went away (nginx's), never sent


class BodyTooLarge(ApiError):
    def __init__(self, limit: int):
        # the rest of the body is not read: the connection closes after the answer
        super().__init__(
            413, "body", f"request body is over the limit of {limit} bytes", "body_too_large", {"Connection": "close"}
        )


class RequestContextMiddleware:
    def __init__(self, app, metrics: ServiceMetrics, max_body_bytes: int, instance_id: str = ""):
        self.app = app
        self.instance_header = (b"x-occupancy-instance", instance_id.encode())
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        given = headers.get("x-request-id", "")
        request_id = given if REQUEST_ID_PATTERN.match(given) else uuid.uuid4().hex
        state = scope.setdefault("state", {})
        state["request_id"] = request_id
        state["t0"] = t0
        status = {"code": 0, "started": False}
        received = {"bytes": 0}
        limit = self.max_body_bytes

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                status["started"] = True
                message = dict(message)
                message["headers"] = [
                    *message.get("headers", []),
                    (b"x-request-id", request_id.encode()),
                    self.instance_header,
                ]
            await send(message)

        async def receive_wrapper():
            message = await receive()
            if message["type"] == "http.request":
                received["bytes"] += len(message.get("body", b""))
                if received["bytes"] > limit:
                    raise BodyTooLarge(limit)
            return message

        self.metrics.in_flight.inc()
        try:
            length = headers.get("content-length")
            if length is not None and (not length.isdigit() or int(length) > limit):
                bad = not length.isdigit()
                problem = (
                    "Content-Length is not a number"
                    if bad
                    else (f"Content-Length {length} is over the limit of {limit} bytes")
                )
                await self._send_error(
                    send_wrapper,
                    request_id,
                    400 if bad else 413,
                    "body",
                    problem,
                    None if bad else "body_too_large",
                    state,
                )
            else:
                await self.app(scope, receive_wrapper, send_wrapper)
        except asyncio.CancelledError:
            # uvicorn cancels the requests still running when its graceful shutdown times out (nothing else cancels
            # a request's task): they get a 503 (a retry reaches another instance) instead of a closed connection,
            # and the task ends here
            state["error"] = ("server", "the server is shutting down")
            if not status["started"]:
                await self._send_error(
                    send_wrapper, request_id, 503, "server", "the server is shutting down; retry later", None, state
                )
        except ClientDisconnect:  # the client went away mid-body: nothing to answer, no fault of the server's
            status["code"] = CLIENT_CLOSED
            state["error"] = ("body", "the client closed the connection before sending all of it")
            state["reject_reason"] = "client_closed"
        except Exception as exc:  # noqa: BLE001 - the last resort: never leak a traceback to the client
            error_log.exception("unhandled error", extra={"fields": {"request_id": request_id}})
            state["error"] = ("server", f"{type(exc).__name__}")
            if not status["started"]:
                await self._send_error(
                    send_wrapper,
                    request_id,
                    500,
                    "server",
                    "internal error; the request id is in the server log",
                    None,
                    state,
                )
        finally:
            self.metrics.in_flight.dec()
            seconds = time.perf_counter() - t0
            path = scope.get("path", "")
            self.metrics.observe_request(path, scope.get("method", ""), status["code"], seconds)
            reason = state.get("reject_reason")
            if reason in REJECT_REASONS:
                self.metrics.rejected.labels(reason).inc()
            self._log(scope, state, request_id, status["code"], seconds, received["bytes"])

    @staticmethod
    async def _send_error(send, request_id, code, field_name, problem, reason, state):
        if reason:
            state["reject_reason"] = reason
        state["error"] = (field_name, problem)
        body = json.dumps({"detail": [{"field": field_name, "problem": problem}], "request_id": request_id}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": code,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    @staticmethod
    def _log(scope, state, request_id, code, seconds, nbytes):
        client = scope.get("client")
        fields = {
            "request_id": request_id,
            "method": scope.get("method"),
            "path": scope.get("path"),
            "status": code,
            "duration_ms": round(1000.0 * seconds, 2),
            "bytes_in": nbytes,
            "client": f"{client[0]}:{client[1]}" if client else None,
        }
        if state.get("timing_ms"):
            fields["timing_ms"] = {k: round(v, 2) for k, v in state["timing_ms"].items()}
        if state.get("error"):
            fields["error"] = {"field": state["error"][0], "problem": state["error"][1]}
        level = logging.ERROR if code >= 500 and code != 503 else logging.INFO
        access_log.log(level, "request", extra={"fields": fields})

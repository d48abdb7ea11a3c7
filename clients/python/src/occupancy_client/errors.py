"""Typed errors. Every error from a server response carries its HTTP status, the server's message (with the
offending field when the server names one, e.g. ``views[2].T_world_cam``) and the request id."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FieldError:
    """One problem the server found: `field` as a path (``views[2].T_world_cam``), `message` what is wrong."""

    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message}" if self.field else self.message


class OccupancyError(Exception):
    """Base class of everything this client raises about a call."""

    def __init__(
        self,
        message: str,
        *,
        status_code: int | None = None,
        request_id: str | None = None,
        errors: list[FieldError] | None = None,
        detail=None,
    ):
        self.message = message
        self.status_code = status_code
        self.request_id = request_id
        self.errors = list(errors or [])
        self.detail = detail
        super().__init__(self._text())

    def _text(self) -> str:
        where = [f"HTTP {self.status_code}"] if self.status_code else []
        if self.request_id:
            where.append(f"request_id={self.request_id}")
        return f"{self.message} ({', '.join(where)})" if where else self.message

    @property
    def fields(self) -> list[str]:
        """The field paths the server named."""
        return [e.field for e in self.errors if e.field]


class InvalidRequest(OccupancyError):
    """422 (invalid input), 413 (body over the limit) or 415 (unsupported content type). Never retried."""


class Unauthorized(OccupancyError):
    """401: missing or wrong API key."""


class SceneNotFound(OccupancyError):
    """404 on a scene: it expired, was deleted or evicted, belongs to another API key, or lives on another server
    instance (behind a load balancer, keep scene requests on the instance named by `SceneRef.instance`). Create the
    scene again. Never retried."""


class Overloaded(OccupancyError):
    """503: the server is at capacity (or not ready yet). `retry_after` is the server's hint in seconds (or None)."""

    def __init__(self, message: str, *, retry_after: float | None = None, **kw):
        self.retry_after = retry_after
        super().__init__(message, **kw)


class ServerError(OccupancyError):
    """Any other 5xx: a bug or failure on the server side."""


class TransportError(OccupancyError):
    """No HTTP response (connection refused or reset, DNS failure, timeout, a closed client), or a 408: the body did
    not reach the server within its deadline. `retryable`: worth another try.

    `may_have_reached_server`: False only when the request provably never left the client (connect error, connect
    timeout, pool timeout); after a read or write timeout, a read or write error or a dropped connection it is True:
    the server may be computing the answer, so a POST is not retried unless the client was built with
    ``retry_timeouts=True``.
    """

    def __init__(self, message: str, *, retryable: bool = False, may_have_reached_server: bool = True, **kw):
        self.retryable = retryable
        self.may_have_reached_server = may_have_reached_server
        super().__init__(message, **kw)


class ProtocolError(OccupancyError):
    """The server answered something this client cannot read (e.g. a malformed body or an unexpected status)."""

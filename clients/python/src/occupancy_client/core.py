"""The client logic, written once for both the sync and the asyncio client (sans-I/O).

Each call is a generator "flow" that yields `Send(request)` and `Sleep(seconds)` operations and returns the
decoded result; `OccupancyClient` and `AsyncOccupancyClient` only differ in how they run those operations
(blocking httpx vs. awaited httpx, `time.sleep` vs. `asyncio.sleep`). Building requests, choosing the body and
response variants, mapping errors and the retry policy all live here. The clock (`ClientCore.clock`) and the
jitter source (`ClientCore.jitter`) are injectable, so tests run the flows without waiting or randomness.
"""

from __future__ import annotations

import email.utils
import json
import random
import time
import uuid
from collections.abc import Callable, Generator, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

import httpx
import numpy as np

from occupancy_client._version import __version__
from occupancy_client.errors import (
    FieldError,
    InvalidRequest,
    OccupancyError,
    Overloaded,
    ProtocolError,
    SceneNotFound,
    ServerError,
    TransportError,
    Unauthorized,
)
from occupancy_client.protocol import ESDF_ENCODINGS, UNKNOWN_POLICIES, VOXEL_ENCODINGS, b64encode, encode_array
from occupancy_client.results import ModelInfo, OccupancyResult, SceneRef, parse_json_result, parse_npz_result
from occupancy_client.views import Camera, View

JSON = "application/json"
NPZ = "application/x-npz"
GRIDS = ("state_u8", "alpha_f16", "visibility_u8")  # voxels="all"
MULTIPART_THRESHOLD_BYTES = 1 << 20  # upload="auto": multipart once the images add up to 1 MiB


@dataclass(frozen=True)
class Voxels:
    """``outputs.voxels``: a grid over the model's workspace box or a sub-box of it.

    :param encoding: any of alpha_f16, state_u8, visibility_u8, occupied_points, occupied_points_pc2 (a ROS
        PointCloud2 buffer of the occupied centres and their alpha: `Grid.pointcloud2`), octomap_bt (an OctoMap
        binary tree: `Grid.octomap_bt`; bounds_min must be a whole number of voxels from the world origin).
    :param bounds_min, bounds_max: sub-box corners (m); None: the workspace's.
    :param voxel_size: edge (m), >= 0.002; None: the model's native resolution.
    :param threshold: alpha at or above which a voxel counts as occupied; None: the server's default (0.5).
    """

    encoding: tuple[str, ...] = ("state_u8", "alpha_f16")
    bounds_min: tuple[float, float, float] | None = None
    bounds_max: tuple[float, float, float] | None = None
    voxel_size: float | None = None
    threshold: float | None = None

    def __post_init__(self):
        enc = (self.encoding,) if isinstance(self.encoding, str) else tuple(self.encoding)
        bad = [e for e in enc if e not in VOXEL_ENCODINGS]
        if bad or not enc:
            raise ValueError(
                f"unknown voxel encoding {bad[0] if bad else '(none)'!r}; choose from {list(VOXEL_ENCODINGS)}"
            )
        object.__setattr__(self, "encoding", enc)

    def to_json(self) -> dict:
        out: dict = {"encoding": list(self.encoding)}
        for name in ("bounds_min", "bounds_max"):
            v = getattr(self, name)
            if v is not None:
                out[name] = [float(x) for x in np.asarray(v, dtype=np.float64).reshape(3)]
        if self.voxel_size is not None:
            out["voxel_size"] = float(self.voxel_size)
        if self.threshold is not None:
            out["threshold"] = float(self.threshold)
        return out


def as_voxels(voxels) -> Voxels | None:
    """None/False: no grid; True: state + alpha; "all": state + alpha + visibility; an encoding name or a list of
    them; a dict of Voxels fields; or a Voxels."""
    if voxels is None or voxels is False:
        return None
    if voxels is True:
        return Voxels()
    if isinstance(voxels, Voxels):
        return voxels
    if voxels == "all":
        return Voxels(encoding=GRIDS)
    if isinstance(voxels, str | list | tuple):
        return Voxels(encoding=voxels)
    if isinstance(voxels, dict):
        return Voxels(**voxels)
    raise TypeError(f"voxels must be a bool, 'all', encoding name(s), a dict or a Voxels, got {type(voxels).__name__}")


def _vec3(v) -> list[float]:
    return [float(x) for x in np.asarray(v, dtype=np.float64).reshape(3)]


def _points_array(points, what: str) -> dict:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{what} must be an (N, 3) array, got shape {list(pts.shape)}")
    return encode_array(pts.astype(np.float32 if pts.dtype == np.float32 else np.float64))


def _unknown_as(value: str | None) -> None:
    if value is not None and value not in UNKNOWN_POLICIES:
        raise ValueError(f"unknown_as must be one of {list(UNKNOWN_POLICIES)}, got {value!r}")


@dataclass(frozen=True)
class Esdf:
    """``outputs.esdf``: a Euclidean signed distance field over the workspace box or a sub-box of it.

    Distances (m) are between voxel centres, less half a voxel: positive in free space, negative inside occupied
    voxels, zero on the faces between them, capped at +-max_distance (see the service's docs/api.md).

    :param encoding: distance_f32 (nx, ny, nz) and / or gradient_f32 (nx, ny, nz, 3); () for point queries only.
    :param bounds_min, bounds_max: sub-box corners (m); None: the workspace's.
    :param voxel_size: edge (m), >= 0.005; None: the server's default (0.01).
    :param threshold: alpha at or above which a voxel is occupied; None: 0.5.
    :param max_distance: the cap (m); None: 0.2.
    :param unknown_as: "occupied" (the server's default) or "free": what voxels no source view sees count as.
    :param points: (N, 3) world points to interpolate distance and gradient at (`DistanceField.at_points`).
    """

    encoding: tuple[str, ...] = ESDF_ENCODINGS
    bounds_min: tuple[float, float, float] | None = None
    bounds_max: tuple[float, float, float] | None = None
    voxel_size: float | None = None
    threshold: float | None = None
    max_distance: float | None = None
    unknown_as: str | None = None
    points: np.ndarray | None = field(default=None, compare=False)

    def __post_init__(self):
        enc = (self.encoding,) if isinstance(self.encoding, str) else tuple(self.encoding)
        bad = [e for e in enc if e not in ESDF_ENCODINGS]
        if bad:
            raise ValueError(f"unknown esdf encoding {bad[0]!r}; choose from {list(ESDF_ENCODINGS)}")
        object.__setattr__(self, "encoding", enc)
        _unknown_as(self.unknown_as)

    def to_json(self) -> dict:
        out: dict = {"encoding": list(self.encoding)}
        for name in ("bounds_min", "bounds_max"):
            if getattr(self, name) is not None:
                out[name] = _vec3(getattr(self, name))
        for name in ("voxel_size", "threshold", "max_distance"):
            if getattr(self, name) is not None:
                out[name] = float(getattr(self, name))
        if self.unknown_as is not None:
            out["unknown_as"] = self.unknown_as
        if self.points is not None:
            out["points"] = _points_array(self.points, "esdf points")
        return out


def as_esdf(esdf) -> Esdf | None:
    """None/False: no field; True: distance + gradient over the workspace; a dict of Esdf fields; or an Esdf."""
    if esdf is None or esdf is False:
        return None
    if esdf is True:
        return Esdf()
    if isinstance(esdf, Esdf):
        return esdf
    if isinstance(esdf, dict):
        return Esdf(**esdf)
    raise TypeError(f"esdf must be a bool, a dict or an Esdf, got {type(esdf).__name__}")


@dataclass(frozen=True)
class Collision:
    """``outputs.collision``: spheres (the robot's collision model, as in cuRobo and MoveIt) against the distance
    field of the whole workspace; each answered with its clearance (distance at the centre - radius, m) and whether
    it collides (clearance < 0).

    :param centers (S, 3): sphere centres in the world frame (m).
    :param radii (S,): radii (m), each below the field's max_distance.
    :param voxel_size, threshold, max_distance, unknown_as: the field's; None: those of the request's `Esdf` when it
        has one, else the server's defaults (0.01 m, 0.5, 0.2 m, "occupied").
    """

    centers: np.ndarray = field(compare=False)
    radii: np.ndarray = field(compare=False)
    voxel_size: float | None = None
    threshold: float | None = None
    max_distance: float | None = None
    unknown_as: str | None = None

    def __post_init__(self):
        c = np.asarray(self.centers, dtype=np.float64)
        r = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        if c.ndim != 2 or c.shape[1] != 3 or len(r) != len(c) or not len(c):
            raise ValueError(f"need centers (S, 3) and radii (S,) with S >= 1, got {list(c.shape)}, {list(r.shape)}")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)
        _unknown_as(self.unknown_as)

    @classmethod
    def from_array(cls, spheres, **kw) -> Collision:
        """(S, 4) rows x, y, z, radius."""
        a = np.asarray(spheres, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 4:
            raise ValueError(f"spheres must be an (S, 4) array of x, y, z, radius, got shape {list(a.shape)}")
        return cls(a[:, :3], a[:, 3], **kw)

    def to_json(self) -> dict:
        out: dict = {
            "spheres": [
                {"center": [float(x) for x in c], "radius": float(r)}
                for c, r in zip(self.centers, self.radii, strict=True)
            ]
        }
        for name in ("voxel_size", "threshold", "max_distance"):
            if getattr(self, name) is not None:
                out[name] = float(getattr(self, name))
        if self.unknown_as is not None:
            out["unknown_as"] = self.unknown_as
        return out


def as_collision(collision) -> Collision | None:
    """None: no query; a Collision; an (S, 4) array of x, y, z, radius; a (centers, radii) pair; or a dict of
    Collision fields."""
    if collision is None:
        return None
    if isinstance(collision, Collision):
        return collision
    if isinstance(collision, dict):
        return Collision(**collision)
    if isinstance(collision, tuple) and len(collision) == 2:
        return Collision(*collision)
    return Collision.from_array(collision)


# ---------------------------------------------------------------- operations the drivers run


@dataclass(frozen=True)
class Send:
    request: httpx.Request


@dataclass(frozen=True)
class Sleep:
    seconds: float


Flow = Generator[Send | Sleep, object, object]


# ---------------------------------------------------------------- retries


Jitter = Callable[[float, float], float]  # jitter(low, high) -> seconds in [low, high], like random.uniform

# RFC 9110 section 9.2.2: repeating one of these has the effect of sending it once
IDEMPOTENT_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "PUT", "DELETE", "TRACE"})


@dataclass(frozen=True)
class RetryPolicy:
    """Retry on 503 (honouring Retry-After) and on connection errors / timeouts, never on anything else.

    A transport error after which the server may be computing the request (read or write timeout, read or write
    error, a connection dropped before the answer: `TransportError.may_have_reached_server`) is retried only for
    idempotent methods (GET: /model), or for any method when `retry_timeouts` is set: retrying a POST
    /occupancy there would add load exactly when the server is slow. A request that provably never left the client
    (connect error, connect timeout, pool timeout) is retried for any method.

    The wait in seconds before retry k + 1 (k = 0, 1, ...):

    * 503 with Retry-After: ``w = min(retry_after, max_retry_after)`` plus a jitter drawn uniformly from
      ``[0, min(max_jitter, jitter_fraction * w)]``, so that clients told the same Retry-After do not come back in
      the same instant, and none comes back earlier than told.
    * otherwise: ``b = min(backoff * 2**k, max_backoff)`` minus a jitter drawn uniformly from
      ``[0, min(max_jitter, jitter_fraction * b)]``; subtracting keeps every wait within `max_backoff`.

    `retries` is the number of retries after the first try.
    """

    retries: int = 3
    backoff: float = 0.5  # s, the first wait without Retry-After
    max_backoff: float = 8.0  # s
    max_retry_after: float = 60.0  # s
    retry_timeouts: bool = False
    jitter_fraction: float = 0.1  # of the wait
    max_jitter: float = 1.0  # s

    def delay(
        self, attempt: int, error: OccupancyError, *, method: str = "GET", jitter: Jitter = random.uniform
    ) -> float | None:
        """Seconds to wait before retry `attempt` + 1 of a `method` request that failed with `error`; None: give up.

        :param method: the request's HTTP method; idempotent ones are retried after timeouts too.
        :param jitter: draws the jitter, ``jitter(low, high)`` in seconds (default `random.uniform`).
        """
        if attempt >= self.retries:
            return None
        if isinstance(error, Overloaded):
            if error.retry_after is None:
                return self._backoff(attempt, jitter)
            wait = min(error.retry_after, self.max_retry_after)
            return wait + jitter(0.0, self._jitter_cap(wait))
        if not (isinstance(error, TransportError) and error.retryable):
            return None
        if error.may_have_reached_server and not (self.retry_timeouts or method.upper() in IDEMPOTENT_METHODS):
            return None
        return self._backoff(attempt, jitter)

    def _jitter_cap(self, wait: float) -> float:
        return min(self.max_jitter, self.jitter_fraction * wait)

    def _backoff(self, attempt: int, jitter: Jitter) -> float:
        wait = min(self.backoff * 2.0**attempt, self.max_backoff)
        return wait - jitter(0.0, self._jitter_cap(wait))


def parse_retry_after(value: str | None) -> float | None:
    """Retry-After as delta-seconds or an HTTP date -> seconds from now (>= 0); None if absent or unreadable."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - datetime.now(UTC)).total_seconds())


# ---------------------------------------------------------------- errors


def _field_errors(detail) -> list[FieldError]:
    if isinstance(detail, str):
        return [FieldError("", detail)]
    if isinstance(detail, dict):
        detail = [detail]
    out = []
    for item in detail or []:
        if isinstance(item, dict):
            name = item.get("field")
            if name is None and item.get("loc") is not None:  # FastAPI's default shape
                name = ".".join(str(p) for p in item["loc"] if p != "body")
            out.append(FieldError(str(name or ""), str(item.get("problem", item.get("msg", item)))))
        else:
            out.append(FieldError("", str(item)))
    return out


def error_from_response(response: httpx.Response) -> OccupancyError | None:
    """The typed error for a non-2xx response (None for 2xx)."""
    status = response.status_code
    if status < 400:
        return None
    request_id = response.headers.get("x-request-id")
    detail = None
    try:
        body = json.loads(response.content)
    except (ValueError, UnicodeDecodeError):
        body = None
    if isinstance(body, dict):
        detail = body.get("detail")
        request_id = body.get("request_id") or request_id
    errors = _field_errors(detail) if detail is not None else []
    text = response.text[:300] if body is None else ""
    message = "; ".join(str(e) for e in errors) or text or response.reason_phrase or f"HTTP {status}"
    kw = {"status_code": status, "request_id": request_id, "errors": errors, "detail": detail}
    if status in (400, 413, 415, 422):
        return InvalidRequest(message, **kw)
    if status == 408:  # the body did not arrive in time: nothing was computed, so any request may be sent again
        return TransportError(
            f"the server did not receive the whole body in time: {message}",
            retryable=True,
            may_have_reached_server=False,
            **kw,
        )
    if status in (401, 403):
        return Unauthorized(message, **kw)
    if status == 404 and any(e.field == "scene_id" for e in errors):
        return SceneNotFound(message, **kw)
    if status == 503:
        return Overloaded(message, retry_after=parse_retry_after(response.headers.get("retry-after")), **kw)
    if status >= 500:
        return ServerError(message, **kw)
    return ProtocolError(f"unexpected HTTP {status}: {message}", **kw)


_RETRYABLE = (httpx.NetworkError, httpx.TimeoutException, httpx.RemoteProtocolError)
# raised before a byte of the request was written: no connection, none free in the pool, or a URL httpx cannot send
_NEVER_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout, httpx.UnsupportedProtocol)


def transport_error(exc: Exception, request: httpx.Request) -> TransportError:
    err = TransportError(
        f"{type(exc).__name__} on {request.method} {request.url}: {exc}",
        request_id=request.headers.get("x-request-id"),
        retryable=isinstance(exc, _RETRYABLE),
        may_have_reached_server=not isinstance(exc, _NEVER_SENT),
    )
    err.__cause__ = exc
    return err


# ---------------------------------------------------------------- the shared client core

INSTANCE_HEADER = "X-Occupancy-Instance"  # names the server instance; a scene lives in one instance's memory


def _frame_field(T_frame_workspace) -> dict:
    if T_frame_workspace is None:
        return {}
    T = np.asarray(T_frame_workspace, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_frame_workspace must be a 4x4 matrix, got shape {list(T.shape)}")
    return {"T_frame_workspace": T.tolist()}


def _pose_refinement_field(pose_refinement) -> dict:
    """The request's pose_refinement: None or False (poses as given), True (the default prior), or a dict with
    any of position_sigma_m, rotation_sigma_deg and table_plane."""
    if pose_refinement is None or pose_refinement is False:
        return {}
    if pose_refinement is True:
        return {"pose_refinement": {}}
    if isinstance(pose_refinement, dict):
        return {"pose_refinement": dict(pose_refinement)}
    raise TypeError(f"pose_refinement must be None, a bool or a dict, got {type(pose_refinement).__name__}")


def _as_views(views) -> list[View]:
    views = [views] if isinstance(views, View) else list(views)
    if not views:
        raise ValueError("give at least one View")
    for i, v in enumerate(views):
        if not isinstance(v, View):
            raise TypeError(
                f"views[{i}] must be a View (see View.from_array / from_file / from_scene), got {type(v).__name__}"
            )
    return views


def _multipart(meta: dict, views: Sequence[View]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts = [
        (f'Content-Disposition: form-data; name="request"\r\nContent-Type: {JSON}\r\n\r\n', json.dumps(meta).encode())
    ]
    for i, v in enumerate(views):
        ext = "jpg" if v.media_type == "image/jpeg" else "png"
        parts.append(
            (
                f'Content-Disposition: form-data; name="image_{i}"; filename="image_{i}.{ext}"\r\n'
                f"Content-Type: {v.media_type}\r\n\r\n",
                v.image,
            )
        )
    body = b"".join(f"--{boundary}\r\n".encode() + head.encode() + data + b"\r\n" for head, data in parts)
    return body + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


class ClientCore:
    """Everything but the I/O: request building, response decoding, errors and retries."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        retries: int = 3,
        backoff: float = 0.5,
        multipart_threshold: int = MULTIPART_THRESHOLD_BYTES,
        clock=time.monotonic,
        retry_timeouts: bool = False,
        jitter: Jitter = random.uniform,
        extra_headers: dict[str, str] | None = None,
    ):
        """:param clock: seconds, monotonic (`wait_flow`'s deadline).
        :param jitter: ``jitter(low, high)`` -> seconds in [low, high], the retry waits' jitter (see `RetryPolicy`);
            e.g. ``random.Random(seed).uniform`` for a reproducible sequence.
        """
        self.base_url = httpx.URL(base_url.rstrip("/") + "/")
        self.api_key = api_key
        self.retry = RetryPolicy(retries=retries, backoff=backoff, retry_timeouts=retry_timeouts)
        self.multipart_threshold = multipart_threshold
        self.clock = clock
        self.jitter = jitter
        self.extra_headers = dict(extra_headers or {})

    # ---- requests

    def headers(self, accept: str = JSON, request_id: str | None = None) -> dict[str, str]:
        """Every request's headers: `extra_headers` (a caller's tracing or routing headers; they may replace the
        User-Agent), then the protocol's own, which they cannot replace."""
        own = {"accept", "authorization", "content-type", "x-request-id", INSTANCE_HEADER.lower()}
        extra = {k: v for k, v in self.extra_headers.items() if k.lower() not in own and k.lower() != "user-agent"}
        agent = next((v for k, v in self.extra_headers.items() if k.lower() == "user-agent"), None)
        h = {"User-Agent": agent or f"workspace-occupancy-client/{__version__}", **extra, "Accept": accept}
        if self.api_key:
            h["Authorization"] = f"Bearer {self.api_key}"
        if request_id:
            h["X-Request-ID"] = request_id
        return h

    def url(self, path: str) -> httpx.URL:
        return self.base_url.join(path.lstrip("/"))

    def occupancy_request(
        self,
        views: Sequence[View] | View,
        voxels=True,
        depth: Iterable[Camera] | None = None,
        points=None,
        mesh: bool = False,
        esdf=None,
        collision=None,
        frame_id: str = "world",
        upload: str = "auto",
        response_format: str = "auto",
        request_id: str | None = None,
        T_frame_workspace=None,
        pose_refinement=None,
    ) -> httpx.Request:
        """Build POST /occupancy.

        Frame: poses, points and sphere centres are in `frame_id`, the model's frame (``"world"``) unless
        `T_frame_workspace` (4, 4) gives the workspace's pose in your frame (e.g. base_link); the answer comes back
        in that frame.

        Poses: as given, or with ``pose_refinement`` (True, or a dict of position_sigma_m, rotation_sigma_deg and
        table_plane) refined by the server from the images first; the answer's camera echoes report the
        corrections.

        Body: JSON with base64 images, or multipart/form-data (a "request" JSON part plus raw "image_<i>" parts) when
        ``upload="multipart"``, or with ``upload="auto"`` once the encoded images add up to 1 MiB.
        Response: npz when ``response_format="npz"``, or with ``"auto"`` whenever a voxel grid, a depth map or an
        ESDF grid is requested (no base64 inflation, no JSON parsing of megabytes); JSON otherwise.
        """
        views = _as_views(views)
        outputs, want_npz = self.outputs(voxels, depth, points, mesh, esdf, collision, response_format)
        extra = {"outputs": outputs, **_frame_field(T_frame_workspace), **_pose_refinement_field(pose_refinement)}
        return self._views_request("occupancy", views, extra, frame_id, upload, want_npz, request_id)

    @staticmethod
    def outputs(
        voxels=None, depth=None, points=None, mesh=False, esdf=None, collision=None, response_format="auto"
    ) -> tuple[dict, bool]:
        """The `outputs` object of a request, and whether to ask for the npz answer (`occupancy_request`)."""
        vox = as_voxels(voxels)
        cams = [depth] if isinstance(depth, Camera) else list(depth or [])
        outputs: dict = {"mesh": bool(mesh)}
        if vox is not None:
            outputs["voxels"] = vox.to_json()
        if cams:
            outputs["depth"] = [c.depth_fields() for c in cams]
        if points is not None:
            outputs["points"] = _points_array(points, "points")
        field_spec = as_esdf(esdf)
        if field_spec is not None:
            outputs["esdf"] = field_spec.to_json()
        spheres = as_collision(collision)
        if spheres is not None:
            outputs["collision"] = spheres.to_json()
        if response_format not in ("auto", "json", "npz"):
            raise ValueError(f"response_format must be 'auto', 'json' or 'npz', got {response_format!r}")
        grids = vox is not None or bool(cams) or (field_spec is not None and bool(field_spec.encoding))
        return outputs, response_format == "npz" or (response_format == "auto" and grids)

    def _views_request(
        self, path: str, views: list[View], extra: dict, frame_id: str, upload: str, want_npz: bool, request_id
    ) -> httpx.Request:
        """POST `path` with `views` (JSON with base64 images, or multipart) and the other top-level fields `extra`."""
        if upload not in ("auto", "json", "multipart"):
            raise ValueError(f"upload must be 'auto', 'json' or 'multipart', got {upload!r}")
        multipart = upload == "multipart" or (
            upload == "auto" and sum(len(v.image) for v in views) >= self.multipart_threshold
        )
        specs = []
        for v in views:
            spec = v.camera_fields()
            if v.name is not None:
                spec["name"] = v.name
            if not multipart:
                spec["image"] = b64encode(v.image)
            specs.append(spec)
        meta = {"views": specs, "frame_id": frame_id, **extra}
        headers = self.headers(NPZ if want_npz else JSON, request_id or uuid.uuid4().hex)
        if multipart:
            body, content_type = _multipart(meta, views)
        else:
            body, content_type = json.dumps(meta, separators=(",", ":")).encode(), JSON
        headers["Content-Type"] = content_type
        return httpx.Request("POST", self.url(path), content=body, headers=headers)

    def scene_request(
        self,
        views: Sequence[View] | View,
        frame_id: str = "world",
        upload: str = "auto",
        request_id: str | None = None,
        T_frame_workspace=None,
        pose_refinement=None,
    ) -> httpx.Request:
        """Build POST /scenes: encode `views` once on the server and cache the scene (body and `pose_refinement` as
        `occupancy_request`; its queries and answers are in `frame_id`)."""
        extra = {**_frame_field(T_frame_workspace), **_pose_refinement_field(pose_refinement)}
        return self._views_request("scenes", _as_views(views), extra, frame_id, upload, False, request_id)

    def scene_query_request(
        self,
        scene: SceneRef,
        voxels=None,
        depth: Iterable[Camera] | None = None,
        points=None,
        mesh: bool = False,
        esdf=None,
        collision=None,
        response_format: str = "auto",
        request_id: str | None = None,
    ) -> httpx.Request:
        """Build POST /scenes/{id}/query (outputs as `occupancy_request`'s, but no voxel grid unless asked). Sends
        `X-Occupancy-Instance: <scene.instance>`, for a load balancer that keeps scene requests on their instance."""
        outputs, want_npz = self.outputs(voxels, depth, points, mesh, esdf, collision, response_format)
        headers = self.headers(NPZ if want_npz else JSON, request_id or uuid.uuid4().hex)
        headers["Content-Type"] = JSON
        headers[INSTANCE_HEADER] = scene.instance
        body = json.dumps({"outputs": outputs}, separators=(",", ":")).encode()
        return httpx.Request("POST", self.url(f"scenes/{scene.scene_id}/query"), content=body, headers=headers)

    def scene_delete_request(self, scene: SceneRef) -> httpx.Request:
        """Build DELETE /scenes/{id}."""
        headers = {**self.headers(), INSTANCE_HEADER: scene.instance}
        return httpx.Request("DELETE", self.url(f"scenes/{scene.scene_id}"), headers=headers)

    # ---- responses

    @staticmethod
    def parse_occupancy(response: httpx.Response) -> OccupancyResult:
        media = response.headers.get("content-type", "").split(";")[0].strip().lower()
        try:
            if media == NPZ:
                result = parse_npz_result(response.content)
            else:
                result = parse_json_result(response.json())
        except Exception as e:  # noqa: BLE001 - untrusted bytes: a truncated or damaged npz fails in many ways
            raise ProtocolError(
                f"cannot read the {media or 'untyped'} response: {e}",
                status_code=response.status_code,
                request_id=response.headers.get("x-request-id"),
            ) from e
        result.request_id = result.request_id or response.headers.get("x-request-id")
        return result

    # ---- flows

    def exchange(self, request: httpx.Request, retry: bool = True) -> Flow:
        """Send with retries (`RetryPolicy`); returns the 2xx response or raises the typed error of the last try."""
        attempt = 0
        while True:
            outcome = yield Send(request)
            if isinstance(outcome, httpx.Response):
                error = error_from_response(outcome)
                if error is None:
                    return outcome
            else:
                error = transport_error(outcome, request)
            delay = self.retry.delay(attempt, error, method=request.method, jitter=self.jitter) if retry else None
            if delay is None:
                raise error
            attempt += 1
            yield Sleep(delay)

    def occupancy_flow(self, views, **kw) -> Flow:
        response = yield from self.exchange(self.occupancy_request(views, **kw))
        return self.parse_occupancy(response)

    def scene_flow(self, views, **kw) -> Flow:
        response = yield from self.exchange(self.scene_request(views, **kw))
        try:
            return SceneRef.from_json(response.json())
        except (ValueError, KeyError, TypeError) as e:
            raise ProtocolError(f"cannot read POST /scenes: {e}", status_code=response.status_code) from e

    def scene_query_flow(self, scene: SceneRef, **kw) -> Flow:
        response = yield from self.exchange(self.scene_query_request(scene, **kw))
        return self.parse_occupancy(response)

    def scene_delete_flow(self, scene: SceneRef, missing_ok: bool = False) -> Flow:
        """DELETE the scene: True when deleted; with `missing_ok`, False where the server no longer has it (404)
        instead of `SceneNotFound`."""
        try:
            yield from self.exchange(self.scene_delete_request(scene))
        except SceneNotFound:
            if missing_ok:
                return False
            raise
        return True

    def model_flow(self) -> Flow:
        response = yield from self.exchange(httpx.Request("GET", self.url("model"), headers=self.headers()))
        try:
            return ModelInfo.from_json(response.json())
        except (ValueError, KeyError, TypeError) as e:
            raise ProtocolError(f"cannot read GET /model: {e}", status_code=response.status_code) from e

    def probe_flow(self, path: str) -> Flow:
        """GET /readyz or /healthz once: True on 200, False on any error response or no connection."""
        outcome = yield Send(httpx.Request("GET", self.url(path), headers=self.headers()))
        return isinstance(outcome, httpx.Response) and outcome.status_code == 200

    def wait_flow(self, timeout: float, interval: float = 0.5) -> Flow:
        deadline = self.clock() + timeout
        while True:
            ready = yield from self.probe_flow("readyz")
            if ready:
                return True
            left = deadline - self.clock()
            if left <= 0:
                raise TransportError(f"the server at {self.base_url} was not ready within {timeout:g} s")
            yield Sleep(min(interval, left))

"""Error mapping (typed exceptions with field messages and request ids) and the retry policy."""

from __future__ import annotations

import asyncio
import email.utils
import time

import httpx
import pytest
from client_fakes import Recorder, answer, error
from occupancy_client import (
    AsyncOccupancyClient,
    InvalidRequest,
    OccupancyError,
    Overloaded,
    ProtocolError,
    ServerError,
    TransportError,
    Unauthorized,
)
from occupancy_client.core import parse_retry_after


@pytest.mark.parametrize(
    "status,cls",
    [
        (422, InvalidRequest),
        (413, InvalidRequest),
        (415, InvalidRequest),
        (400, InvalidRequest),
        (401, Unauthorized),
        (500, ServerError),
        (502, ServerError),
        (404, ProtocolError),
    ],
)
def test_status_maps_to_a_typed_error_and_is_not_retried(make_client, view, status, cls):
    rec = Recorder(*[error(status)] * 5)
    client = make_client(rec, retries=4)
    with pytest.raises(cls) as info:
        client.occupancy(view)
    e = info.value
    assert isinstance(e, OccupancyError)
    assert e.status_code == status and e.request_id == "rid-err"
    assert e.fields == ["views[0].T_world_cam"] and e.errors[0].message == "rotation is not orthonormal"
    assert "views[0].T_world_cam: rotation is not orthonormal" in str(e) and "rid-err" in str(e)
    assert len(rec.requests) == 1 and client.slept == []


def test_422_with_several_fields(make_client, view):
    body = {
        "detail": [
            {"field": "views[0].K", "problem": "bad"},
            {"field": "outputs.voxels.voxel_size", "problem": "too small"},
        ],
        "request_id": "r2",
    }
    client = make_client(Recorder(httpx.Response(422, json=body)))
    with pytest.raises(InvalidRequest) as info:
        client.occupancy(view)
    assert info.value.fields == ["views[0].K", "outputs.voxels.voxel_size"]


def test_fastapi_default_detail_and_plain_text_bodies(make_client, view):
    fastapi_style = {"detail": [{"loc": ["body", "views", 0, "K"], "msg": "Field required", "type": "missing"}]}
    client = make_client(
        Recorder(
            httpx.Response(422, json=fastapi_style, headers={"x-request-id": "h-1"}),
            httpx.Response(502, text="Bad Gateway from the proxy"),
        ),
        retries=0,
    )
    with pytest.raises(InvalidRequest) as info:
        client.occupancy(view)
    assert info.value.fields == ["views.0.K"] and info.value.request_id == "h-1"
    with pytest.raises(ServerError, match="Bad Gateway from the proxy"):
        client.occupancy(view)


def test_503_is_retried_after_retry_after(make_client, view):
    rec = Recorder(
        error(503, "server", "at capacity", headers={"Retry-After": "2"}),
        error(503, "server", "at capacity", headers={"Retry-After": "0"}),
    )
    client = make_client(rec, retries=3)
    r = client.occupancy(view)
    assert r.grid is not None and len(rec.requests) == 3
    assert client.slept == [2.0, 0.0]
    # every retry re-sends the same request (same request id, same body)
    assert len({q.headers["x-request-id"] for q in rec.requests}) == 1
    assert len({q.content for q in rec.requests}) == 1


def test_503_without_retry_after_backs_off_exponentially(make_client, view):
    rec = Recorder(*[httpx.Response(503)] * 3)
    client = make_client(rec, retries=3, backoff=0.1)
    assert client.occupancy(view).grid is not None
    assert client.slept == pytest.approx([0.1, 0.2, 0.4])


def test_503_exhausted_raises_overloaded_with_retry_after(make_client, view):
    rec = Recorder(*[error(503, "server", "at capacity", headers={"Retry-After": "7"})] * 3)
    client = make_client(rec, retries=2)
    with pytest.raises(Overloaded) as info:
        client.occupancy(view)
    assert info.value.retry_after == 7.0 and info.value.status_code == 503
    assert len(rec.requests) == 3 and client.slept == [7.0, 7.0]


def test_retry_after_is_capped(make_client, view):
    client = make_client(Recorder(error(503, headers={"Retry-After": "3600"})), retries=1)
    client.occupancy(view)
    assert client.slept == [60.0]


def test_connection_errors_are_retried_then_raised(make_client, view):
    rec = Recorder(httpx.ConnectError("refused"), httpx.ReadTimeout("slow"), answer)
    client = make_client(rec, retries=3, backoff=0.5)
    assert client.occupancy(view).grid is not None
    assert client.slept == [0.5, 1.0] and len(rec.requests) == 3
    rec = Recorder(*[httpx.ConnectError("refused")] * 3)
    client = make_client(rec, retries=2)
    with pytest.raises(TransportError, match="ConnectError.*refused") as info:
        client.occupancy(view)
    assert isinstance(info.value.__cause__, httpx.ConnectError) and len(rec.requests) == 3


def test_unsupported_protocol_is_not_retried(make_client, view):
    rec = Recorder(httpx.UnsupportedProtocol("ftp"))
    client = make_client(rec, retries=3)
    with pytest.raises(TransportError):
        client.occupancy(view)
    assert len(rec.requests) == 1


def test_422_between_503s_stops_retrying(make_client, view):
    rec = Recorder(error(503, headers={"Retry-After": "1"}), error(422), answer)
    client = make_client(rec, retries=5)
    with pytest.raises(InvalidRequest):
        client.occupancy(view)
    assert len(rec.requests) == 2


def test_malformed_success_body_is_a_protocol_error(make_client, view):
    client = make_client(Recorder(httpx.Response(200, content=b"not json", headers={"x-request-id": "x"})))
    with pytest.raises(ProtocolError, match="cannot read") as info:
        client.occupancy(view, voxels=None)
    assert info.value.request_id == "x"


def test_retry_after_http_date():
    when = email.utils.formatdate(time.time() + 30, usegmt=True)
    assert 25 <= parse_retry_after(when) <= 31
    assert parse_retry_after("1.5") == 1.5
    assert parse_retry_after("soon") is None and parse_retry_after(None) is None
    assert parse_retry_after(email.utils.formatdate(0, usegmt=True)) == 0.0


def test_unreachable_server_is_not_ready(make_client):
    client = make_client(Recorder(httpx.ConnectError("refused")))
    assert client.ready() is False
    client = make_client(Recorder(*[httpx.ConnectError("refused")] * 100), retries=0)
    with pytest.raises(TransportError, match="not ready within 1 s"):
        client.wait_until_ready(timeout=1.0, interval=0.3)
    assert client.slept == pytest.approx([0.3, 0.3, 0.3, 0.1])


def test_async_client_retries_the_same_way(view):
    rec = Recorder(error(503, headers={"Retry-After": "1"}), httpx.ConnectError("refused"), error(422))
    slept = []

    async def fake_sleep(s):
        slept.append(s)

    async def go():
        async with AsyncOccupancyClient(
            "http://test.invalid", transport=httpx.MockTransport(rec), retries=5, backoff=0.25
        ) as client:
            client._sleep = fake_sleep
            await client.occupancy(view)

    with pytest.raises(InvalidRequest):
        asyncio.run(go())
    assert slept == [1.0, 0.5] and len(rec.requests) == 3

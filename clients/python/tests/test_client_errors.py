"""Error mapping (typed exceptions with field messages and request ids) and the retry policy."""

from __future__ import annotations

import asyncio
import email.utils
import random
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
    RetryPolicy,
    ServerError,
    TransportError,
    Unauthorized,
)
from occupancy_client.core import parse_retry_after

MODEL = {"name": "m", "version": "1", "workspace": {"bounds_min": [-0.3, -0.4, 0], "bounds_max": [0.3, 0.4, 0.3]}}
# raised before the request left the client vs. after it may have reached the server
NEVER_SENT = [httpx.ConnectError("refused"), httpx.ConnectTimeout("connect"), httpx.PoolTimeout("pool")]
MAYBE_SENT = [
    httpx.ReadTimeout("slow"),
    httpx.WriteTimeout("slow upload"),
    httpx.ReadError("reset"),
    httpx.WriteError("broken pipe"),
    httpx.RemoteProtocolError("Server disconnected without sending a response."),
]


def highest(low: float, high: float) -> float:
    """A jitter source that always draws the largest jitter."""
    return high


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
    # the old default also retried a ReadTimeout here; a POST is now retried only when it never reached the server
    rec = Recorder(*NEVER_SENT, answer)
    client = make_client(rec, retries=3, backoff=0.5)
    assert client.occupancy(view).grid is not None
    assert client.slept == [0.5, 1.0, 2.0] and len(rec.requests) == 4
    assert len({q.headers["x-request-id"] for q in rec.requests}) == 1
    rec = Recorder(*[httpx.ConnectError("refused")] * 3)
    client = make_client(rec, retries=2)
    with pytest.raises(TransportError, match="ConnectError.*refused") as info:
        client.occupancy(view)
    assert isinstance(info.value.__cause__, httpx.ConnectError) and len(rec.requests) == 3
    assert info.value.may_have_reached_server is False


@pytest.mark.parametrize("exc", MAYBE_SENT, ids=lambda e: type(e).__name__)
def test_post_that_may_have_reached_the_server_is_sent_once_by_default(make_client, view, exc):
    rec = Recorder(*[exc] * 5)
    client = make_client(rec, retries=3)
    with pytest.raises(TransportError, match=type(exc).__name__) as info:
        client.occupancy(view)
    assert info.value.__cause__ is exc and info.value.retryable and info.value.may_have_reached_server
    assert len(rec.requests) == 1 and client.slept == []


@pytest.mark.parametrize("exc", MAYBE_SENT, ids=lambda e: type(e).__name__)
def test_retry_timeouts_opt_in_retries_the_post(make_client, view, exc):
    rec = Recorder(*[exc] * 5)
    client = make_client(rec, retries=3, backoff=0.5, retry_timeouts=True)
    with pytest.raises(TransportError) as info:
        client.occupancy(view)
    assert info.value.__cause__ is exc
    assert len(rec.requests) == 4 and client.slept == [0.5, 1.0, 2.0]
    rec = Recorder(exc, answer)
    assert make_client(rec, retry_timeouts=True).occupancy(view).grid is not None and len(rec.requests) == 2


def test_get_is_retried_after_a_timeout_by_default(make_client):
    rec = Recorder(httpx.ReadTimeout("slow"), httpx.RemoteProtocolError("dropped"), httpx.Response(200, json=MODEL))
    client = make_client(rec, retries=3, backoff=0.5)
    assert client.model().name == "m"
    assert [q.method for q in rec.requests] == ["GET"] * 3 and client.slept == [0.5, 1.0]


def test_retry_policy_decides_by_method_and_by_whether_the_request_was_sent():
    sent = TransportError("ReadTimeout", retryable=True)
    never_sent = TransportError("ConnectError", retryable=True, may_have_reached_server=False)
    no_jitter = RetryPolicy(jitter_fraction=0.0)
    assert no_jitter.delay(0, sent, method="POST") is None
    assert no_jitter.delay(0, sent, method="GET") == 0.5 and no_jitter.delay(1, sent) == 1.0  # GET by default
    assert no_jitter.delay(0, never_sent, method="POST") == 0.5
    assert RetryPolicy(jitter_fraction=0.0, retry_timeouts=True).delay(0, sent, method="POST") == 0.5
    assert no_jitter.delay(3, never_sent, method="POST") is None  # retries used up
    assert no_jitter.delay(0, TransportError("UnsupportedProtocol"), method="GET") is None


def test_503_retry_after_gets_an_added_jitter(make_client, view):
    rec = Recorder(*[error(503, headers={"Retry-After": "2"})] * 3)
    client = make_client(rec, retries=3, jitter=highest)
    assert client.occupancy(view).grid is not None and len(rec.requests) == 4
    assert client.slept == pytest.approx([2.2] * 3)  # 2 s + min(1 s, 10 % of 2 s)
    client = make_client(
        Recorder(*[error(503, headers={"Retry-After": "2"})] * 20), retries=20, jitter=random.Random(7).uniform
    )
    client.occupancy(view)
    assert all(2.0 <= s <= 2.2 for s in client.slept) and len(set(client.slept)) == 20


def test_huge_retry_after_is_capped_before_the_jitter(make_client, view):
    client = make_client(Recorder(error(503, headers={"Retry-After": str(10**6)})), retries=1, jitter=highest)
    client.occupancy(view)
    assert client.slept == [61.0]  # max_retry_after 60 s + the jitter's cap, 1 s


def test_retry_after_as_an_http_date(make_client, view):
    when = email.utils.formatdate(time.time() + 30, usegmt=True)  # whole seconds: 29..30 s from now
    client = make_client(Recorder(error(503, headers={"Retry-After": when})), retries=1, jitter=highest)
    client.occupancy(view)
    (slept,) = client.slept
    assert 28.0 + 1.0 <= slept <= 30.0 + 1.0


def test_backoff_jitter_stays_within_max_backoff(make_client, view):
    client = make_client(Recorder(*[httpx.Response(503)] * 6), retries=6, backoff=1.0, jitter=highest)
    client.occupancy(view)
    assert client.slept == pytest.approx([0.9, 1.8, 3.6, 7.2, 7.2, 7.2])  # 1, 2, 4, 8, 8, 8 s less 10 %
    client = make_client(Recorder(*[httpx.Response(503)] * 8), retries=8, backoff=1.0, jitter=random.Random(3).uniform)
    client.occupancy(view)
    bases = [1.0, 2.0, 4.0, 8.0, 8.0, 8.0, 8.0, 8.0]
    assert all(0.9 * b <= s <= b <= 8.0 for s, b in zip(client.slept, bases, strict=True))
    assert len(set(client.slept[3:])) == 5  # the capped waits differ: no lockstep at max_backoff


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
            client.core.jitter = highest
            await client.occupancy(view)

    with pytest.raises(InvalidRequest):
        asyncio.run(go())
    assert slept == pytest.approx([1.1, 0.45])  # 1 s + 10 %; 0.25 s * 2 - 10 % and len(rec.requests) == 3


@pytest.mark.parametrize("retry_timeouts,attempts", [(False, 1), (True, 3)])
def test_async_client_retries_a_timed_out_post_only_when_asked(view, retry_timeouts, attempts):
    rec = Recorder(*[httpx.ReadTimeout("slow")] * 5)
    slept = []

    async def fake_sleep(s):
        slept.append(s)

    async def go():
        async with AsyncOccupancyClient(
            "http://test.invalid", transport=httpx.MockTransport(rec), retries=2, retry_timeouts=retry_timeouts
        ) as client:
            client._sleep = fake_sleep
            await client.occupancy(view)

    with pytest.raises(TransportError, match="ReadTimeout"):
        asyncio.run(go())
    assert len(rec.requests) == attempts and len(slept) == attempts - 1


@pytest.mark.parametrize("damage", ["half", "flipped", "empty"])
def test_a_truncated_or_damaged_npz_answer_is_a_protocol_error(make_client, view, damage):
    """A proxy or a dropped connection can cut the body: an OccupancyError like any unreadable answer."""
    answered = []
    make_client(lambda request: answered.append(answer(request)) or answered[-1]).occupancy(view)
    good = answered[0]
    assert good.headers["content-type"] == "application/x-npz"
    data = good.content
    data = {"half": data[: len(data) // 2], "flipped": data[:200] + bytes([data[200] ^ 0xFF]) + data[201:]}.get(
        damage, b""
    )
    bad = httpx.Response(200, content=data, headers={**good.headers, "content-length": str(len(data))})
    client = make_client(Recorder(bad))
    with pytest.raises(ProtocolError, match="cannot read the application/x-npz response"):
        client.occupancy(view)


def test_408_is_a_retryable_transport_error_even_for_a_post(make_client, view):
    """The body did not reach the server in time: nothing was computed, so sending it again is safe."""
    client = make_client(Recorder(error(408, field="body", problem="the body did not arrive"), error(408)))
    with pytest.raises(TransportError) as info:
        make_client(Recorder(*[error(408)] * 3), retries=0).occupancy(view)
    assert info.value.status_code == 408 and not info.value.may_have_reached_server
    assert client.occupancy(view).grid is not None  # two 408s, then the answer
    assert len(client.slept) == 2


def test_a_closed_client_raises_an_occupancy_error(make_client, view):
    client = make_client(Recorder())
    client.close()
    with pytest.raises(TransportError, match="this client is closed"):
        client.occupancy(view)

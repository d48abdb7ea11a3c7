"""Prometheus metrics of one app instance (its own registry, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
ROUTES = (
    "/occupancy",
    "/scenes",
    "/scenes/{id}/query",
    "/scenes/{id}",
    "/model",
    "/healthz",
    "/readyz",
    "/metrics",
    "/docs",
    "/openapi.json",
    "/redoc",
)
METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")
REJECT_REASONS = (
    "invalid_input",
    "unauthorized",
    "body_too_large",
    "unsupported_media_type",
    "at_capacity",
    "not_ready",
    "timeout",
    "deadline",
    "scene_not_found",
    "client_closed",
)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "occupancy_http_requests",
            "HTTP requests by route, method and status",
            ["route", "method", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "occupancy_http_request_duration_seconds",
            "HTTP request latency by route and status",
            ["route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage = Histogram(
            "occupancy_stage_duration_seconds",
            "Inference stage latency (timing_ms stages)",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.in_flight = Gauge("occupancy_http_requests_in_flight", "HTTP requests being served", registry=r)
        self.inferences_running = Gauge("occupancy_inferences_running", "Inferences computing now", registry=r)
        self.inferences_waiting = Gauge("occupancy_inferences_waiting", "Inferences waiting for a slot", registry=r)
        self.rejected = Counter("occupancy_rejected_requests", "Requests refused, by reason", ["reason"], registry=r)
        self.scenes_cached = Gauge("occupancy_scenes_cached", "Scenes cached by POST /scenes", registry=r)
        self.scene_memory = Gauge(
            "occupancy_scene_memory_bytes", "Bytes the cached scenes hold (volumes, views, cached grids)", registry=r
        )
        self.ready = Gauge("occupancy_ready", "1 when the model is loaded and warmed up", registry=r)
        for reason in REJECT_REASONS:
            self.rejected.labels(reason)

    @staticmethod
    def route_label(path: str) -> str:
        if path.startswith("/scenes/"):  # ids never become labels
            rest = path[len("/scenes/") :]
            if "/" not in rest:
                return "/scenes/{id}"
            if rest.count("/") == 1 and rest.endswith("/query"):
                return "/scenes/{id}/query"
            return "other"
        return path if path in ROUTES else "other"

    @staticmethod
    def method_label(method: str) -> str:
        return method if method in METHODS else "other"

    @staticmethod
    def status_label(status: int) -> str:
        return str(status) if 100 <= status <= 599 else "other"

    def observe_request(self, path: str, method: str, status: int, seconds: float) -> None:
        """Count one request; every label comes from a fixed set, so made-up paths or methods add no series."""
        route = self.route_label(path)
        self.requests.labels(route, self.method_label(method), self.status_label(status)).inc()
        self.latency.labels(route, self.status_label(status)).observe(seconds)

    def observe_stages(self, timing_ms: dict[str, float]) -> None:
        """Stage names come from the engine's fixed timing keys."""
        for stage, ms in timing_ms.items():
            if ms > 0:
                self.stage.labels(stage).observe(ms / 1000.0)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST

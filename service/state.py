"""The per-app service state: settings, metrics, limiter and (once loaded) the engine adapter."""

from __future__ import annotations

import logging
import signal
import time

from occupancy_service.engine_adapter import EngineAdapter
from occupancy_service.limiter import InferenceLimiter
from occupancy_service.metrics import ServiceMetrics
from occupancy_service.scenes import SceneStore
from occupancy_service.settings import Settings

log = logging.getLogger("occupancy.service")


class ServiceState:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.api_keys = settings.resolved_api_keys()
        self.api_key = self.api_keys[0] if self.api_keys else None
        self.scenes = SceneStore(settings.max_scenes, settings.max_scene_memory_bytes, settings.scene_ttl_s)
        self.instance_id = settings.instance_id
        self.metrics = ServiceMetrics()
        # read at every scrape, so that scenes past their TTL leave the gauges when they expire
        self.metrics.scenes_cached.set_function(lambda: len(self.scenes))
        self.metrics.scene_memory.set_function(lambda: self.scenes.memory_bytes)
        self.limiter = InferenceLimiter(settings.concurrency, settings.queue)
        self.adapter: EngineAdapter | None = None
        self.ready = False
        self.status = "starting"
        self.load_failed: str | None = None  # why the model did not load (`load`), if it did not
        self.retry_after = settings.retry_after_s
        self._health: dict[str, str] = {}

    def readiness(self) -> str | None:
        """None when ready for work, else why not (for the log; /readyz tells clients only 'not ready')."""
        if not self.ready:
            return self.status
        busy = self.limiter.oldest_busy_s()
        limit = self.settings.request_timeout_s + self.settings.stuck_ready_margin_s
        if busy > limit:
            deadline = self.settings.request_timeout_s
            return f"a compute slot has been busy {busy:.1f} s, past the deadline of {deadline} s"
        return None

    def liveness(self) -> str | None:
        """None while alive, else why the process should be restarted."""
        if self.load_failed:
            return self.load_failed
        busy = self.limiter.oldest_busy_s()
        if busy > self.settings.liveness_timeout_s:
            return f"a compute slot has been busy {busy:.1f} s (liveness timeout {self.settings.liveness_timeout_s} s)"
        return None

    def log_health(self, probe: str, reason: str | None) -> None:
        """Log each change of a probe's answer, with the reason."""
        if self._health.get(probe, "ok") != (reason or "ok"):
            if reason:
                log.warning(f"{probe}: failing", extra={"fields": {"reason": reason}})
            else:
                log.info(f"{probe}: passing again")
        self._health[probe] = reason or "ok"

    @property
    def model_ref(self) -> dict:
        m = self.adapter.manifest
        return {"name": str(m["name"]), "version": str(m["version"])}

    async def load(self) -> None:
        """Build the engine and run one warm-up inference in the inference pool; then report ready."""
        s = self.settings
        try:
            self.status = "loading model"
            t0 = time.perf_counter()
            adapter = await self.limiter.run_unlimited(
                lambda: EngineAdapter(s.model_dir, s.threads, s.precision, s.engine_limits(), s.onnx_precision)
            )
            load_ms = 1000.0 * (time.perf_counter() - t0)
            warm_ms = 0.0
            if s.warmup:
                self.status = "warming up"
                t0 = time.perf_counter()
                await self.limiter.run_unlimited(adapter.warmup)
                warm_ms = 1000.0 * (time.perf_counter() - t0)
            self.adapter = adapter
            self.ready = True
            self.status = "ready"
            self.metrics.ready.set(1)
            log.info(
                "ready",
                extra={
                    "fields": {
                        "model_dir": str(adapter.model_dir),
                        "model": self.model_ref,
                        "precision": adapter.engine.precision,
                        "onnx_precision": adapter.engine.onnx_precision,
                        "threads": adapter.engine.threads,
                        "load_ms": round(load_ms, 1),
                        "warmup_ms": round(warm_ms, 1),
                        "limits": s.limits_dict(),
                    }
                },
            )
        except Exception as e:  # noqa: BLE001 - reported by the log, /readyz and /healthz
            self.status = f"failed: {e}"
            self.load_failed = f"the model did not load ({e})"
            log.exception("model load or warm-up failed: the server stops")
            # a server that can never be ready stops, and /healthz says so until it has: waiting would leave it up
            # and never ready (a folder whose checksums pass but whose files do not load)
            signal.raise_signal(signal.SIGTERM)

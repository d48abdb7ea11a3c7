"""Service settings: environment variables `OCCUPANCY_*` (the CLI's `serve` flags write the same variables).

Every limit here is enforced by the service and reported by `GET /model`.
"""

from __future__ import annotations

import os
import re
import secrets
import socket
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from occupancy.engine import EngineLimits

ENV_PREFIX = "OCCUPANCY_"
MiB = 1024 * 1024
INSTANCE_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


class SettingsError(ValueError):
    """A bad setting; the message names the environment variable."""


def cpu_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _default_concurrency() -> int:
    return max(1, cpu_count() // 2)


@dataclass
class Settings:
    """All knobs of the service. Field `x` is read from `OCCUPANCY_X` (e.g. `max_voxels` <- `OCCUPANCY_MAX_VOXELS`)."""

    model_dir: str | None = None  # None: the shipped models/default
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    threads: int | None = None  # torch / onnxruntime threads per inference; None: cores // concurrency
    precision: str = "auto"  # of the renderer MLP: auto | bf16 | fp32
    onnx_precision: str = "auto"  # of the ONNX graphs: auto (int8 where the model has it: the U-Net) | fp32 | int8
    api_key: str | None = field(default=None, repr=False)
    api_key_file: str | None = None
    max_body_bytes: int = 32 * MiB
    max_views: int = EngineLimits.max_views
    max_image_pixels: int = EngineLimits.max_image_pixels
    max_voxels: int = EngineLimits.max_voxels
    max_points: int = EngineLimits.max_points
    max_depth_pixels: int = EngineLimits.max_depth_pixels
    max_rgb_pixels: int = EngineLimits.max_rgb_pixels
    max_spheres: int = EngineLimits.max_spheres  # collision spheres of one request
    concurrency: int = field(default_factory=_default_concurrency)  # inferences computed at once
    queue: int | None = None  # requests waiting for a compute slot; None: 2 * concurrency
    retry_after_s: int = 1
    request_timeout_s: float = 5.0  # deadline of a request from arrival: body, queue and compute; then 503
    stuck_ready_margin_s: float = 2.0  # /readyz answers 503 while a slot is busy past the deadline by this much
    liveness_timeout_s: float | None = None  # /healthz: 503 while a slot is busy this long; None: max(60, 4 x deadline)
    max_connections: int = 64  # open connections and requests at once (uvicorn's limit_concurrency); then 503
    keep_alive_s: int = 5  # idle keep-alive connections are closed after this many seconds
    warmup: bool = True
    log_level: str = "info"
    graceful_timeout_s: int = 30  # on SIGTERM: in-flight requests get this long, then the process exits
    max_scenes: int = 32  # scenes cached by POST /scenes at once; beyond, the least recently used is evicted
    max_scene_memory_bytes: int = 512 * MiB  # their volumes, views and cached grids together; beyond, LRU eviction
    scene_ttl_s: float = 600.0  # a cached scene expires this long after its creation
    instance_id: str | None = None  # names this process in answers (X-Occupancy-Instance); None: host + random id

    def __post_init__(self) -> None:
        if self.concurrency < 1:
            raise SettingsError(f"{ENV_PREFIX}CONCURRENCY must be >= 1, got {self.concurrency}")
        if self.queue is None:
            self.queue = 2 * self.concurrency
        if self.threads is None:
            self.threads = max(1, cpu_count() // self.concurrency)
        for name in (
            "port",
            "workers",
            "threads",
            "max_body_bytes",
            "max_views",
            "max_image_pixels",
            "max_voxels",
            "max_depth_pixels",
            "max_rgb_pixels",
            "concurrency",
            "retry_after_s",
            "max_connections",
            "keep_alive_s",
            "max_scene_memory_bytes",
        ):
            if getattr(self, name) < 1:
                raise SettingsError(f"{ENV_PREFIX}{name.upper()} must be >= 1, got {getattr(self, name)}")
        for name in ("queue", "max_points", "max_spheres", "graceful_timeout_s", "max_scenes"):
            if getattr(self, name) < 0:
                raise SettingsError(f"{ENV_PREFIX}{name.upper()} must be >= 0, got {getattr(self, name)}")
        if self.liveness_timeout_s is None:
            self.liveness_timeout_s = max(60.0, 4 * self.request_timeout_s)
        for name in ("request_timeout_s", "stuck_ready_margin_s", "liveness_timeout_s"):
            if not 0 < getattr(self, name) < 86400:
                raise SettingsError(f"{ENV_PREFIX}{name.upper()} must be in (0, 86400) s, got {getattr(self, name)}")
        if self.liveness_timeout_s <= self.request_timeout_s + self.stuck_ready_margin_s:
            raise SettingsError(
                f"{ENV_PREFIX}LIVENESS_TIMEOUT_S ({self.liveness_timeout_s}) must exceed REQUEST_TIMEOUT_S + "
                f"STUCK_READY_MARGIN_S ({self.request_timeout_s + self.stuck_ready_margin_s})"
            )
        if self.max_views > EngineLimits.max_views:
            raise SettingsError(f"{ENV_PREFIX}MAX_VIEWS must be <= {EngineLimits.max_views} (the model's maximum)")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise SettingsError(f"{ENV_PREFIX}PRECISION must be auto, bf16 or fp32, got {self.precision!r}")
        if self.onnx_precision not in ("auto", "fp32", "int8"):
            raise SettingsError(f"{ENV_PREFIX}ONNX_PRECISION must be auto, fp32 or int8, got {self.onnx_precision!r}")
        if not 0 < self.scene_ttl_s < 86400:
            raise SettingsError(f"{ENV_PREFIX}SCENE_TTL_S must be in (0, 86400) s, got {self.scene_ttl_s}")
        self._instance_generated = self.instance_id is None
        if self.instance_id is None:  # each worker process draws its own: each is an instance of its own
            self.instance_id = f"{socket.gethostname()}-{secrets.token_hex(4)}"
        if not INSTANCE_ID_PATTERN.match(self.instance_id):
            raise SettingsError(f"{ENV_PREFIX}INSTANCE_ID must match {INSTANCE_ID_PATTERN.pattern}")
        if self.api_key is not None and not self.api_key.strip():
            raise SettingsError(f"{ENV_PREFIX}API_KEY is set but empty")

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides) -> Settings:
        environ = os.environ if environ is None else environ
        values: dict = {}
        for f in fields(cls):
            raw = environ.get(ENV_PREFIX + f.name.upper())
            if f.name == "api_key" and raw is not None and not raw.strip():
                raise SettingsError(
                    f"{ENV_PREFIX}API_KEY is set but empty: unset it to serve without a key, or give a key"
                )
            if raw is None or raw == "":
                continue
            values[f.name] = _parse(f, raw)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def to_env(self) -> dict[str, str]:
        """The environment that reproduces these settings (for uvicorn worker processes)."""
        out = {}
        for k, v in asdict(self).items():
            if k == "instance_id" and self._instance_generated:
                continue
            if v is not None:
                out[ENV_PREFIX + k.upper()] = str(v).lower() if isinstance(v, bool) else str(v)
        return out

    def engine_limits(self) -> EngineLimits:
        return EngineLimits(
            max_views=self.max_views,
            max_image_pixels=self.max_image_pixels,
            max_voxels=self.max_voxels,
            max_points=self.max_points,
            max_depth_pixels=self.max_depth_pixels,
            max_rgb_pixels=self.max_rgb_pixels,
            max_spheres=self.max_spheres,
        )

    def resolved_api_key(self) -> str | None:
        """The key from OCCUPANCY_API_KEY, else the first of the file OCCUPANCY_API_KEY_FILE, else None."""
        keys = self.resolved_api_keys()
        return keys[0] if keys else None

    def resolved_api_keys(self) -> tuple[str, ...]:
        """The keys the server accepts: OCCUPANCY_API_KEY (one), else the lines of OCCUPANCY_API_KEY_FILE (one key
        a line, blank lines ignored: one per client, so that scenes are scoped to each), else none."""
        if self.api_key:
            return (self.api_key.strip(),)
        if self.api_key_file:
            try:
                text = Path(self.api_key_file).read_text()
            except OSError as e:
                raise SettingsError(f"{ENV_PREFIX}API_KEY_FILE: cannot read {self.api_key_file} ({e})") from None
            keys = tuple(dict.fromkeys(line.strip() for line in text.splitlines() if line.strip()))
            if not keys:
                raise SettingsError(f"{ENV_PREFIX}API_KEY_FILE: {self.api_key_file} is empty")
            return keys
        return ()

    def limits_dict(self) -> dict:
        return {
            "max_body_bytes": self.max_body_bytes,
            **self.engine_limits().to_dict(),
            "concurrency": self.concurrency,
            "queue": self.queue,
            "request_timeout_s": self.request_timeout_s,
            "max_scenes": self.max_scenes,
            "max_scene_memory_bytes": self.max_scene_memory_bytes,
            "scene_ttl_s": self.scene_ttl_s,
        }


def _parse(f, raw: str):
    name = ENV_PREFIX + f.name.upper()
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    try:
        if kind.startswith("int"):
            return int(raw)
        if kind.startswith("float"):
            return float(raw)
        if kind.startswith("bool"):
            low = raw.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(raw)
    except ValueError:
        raise SettingsError(f"{name}: cannot parse {raw!r} as {kind.split(' ')[0]}") from None
    return raw

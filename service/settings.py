"""Service settings: a typed pydantic-settings model, read from environment variables `OCCUPANCY_*` (`from_env`).

The `occupancy serve` flags are generated from these fields (occupancy_cli.main), so every setting here is also a
flag but `api_key`. Every limit here is enforced by the service and reported by `GET /model`.
"""

from __future__ import annotations

import math
import os
import re
import secrets
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, EnvSettingsSource, PydanticBaseSettingsSource, SettingsConfigDict

from occupancy.limits import EngineLimits
from occupancy.precision import ONNX_PRECISIONS, PRECISIONS
from occupancy_client.protocol import closest_name

ENV_PREFIX = "OCCUPANCY_"
# the project's OCCUPANCY_* variables that are no service setting: the simulator's cache folder (occupancy.sim.objects)
OTHER_VARIABLES = ("OCCUPANCY_SIM_CACHE_DIR",)
# what Kubernetes injects for a Service named "occupancy" (service links), besides OCCUPANCY_PORT
SERVICE_LINK_VARIABLES = re.compile(r"^OCCUPANCY_(SERVICE_HOST|SERVICE_PORT(_\w+)?|PORT_\d+_(TCP|UDP|SCTP)(_\w+)?)$")
MiB = 1024 * 1024
INSTANCE_ID_PATTERN = r"^[A-Za-z0-9._:\-]{1,128}$"
DAY_S = 86400.0


class SettingsError(ValueError):
    """A bad setting; the message names the environment variable."""


def _did_you_mean(name: str, names: set[str]) -> str:
    """The setting whose name (after the prefix) is closest to the variable `name`'s, as a hint."""
    close = closest_name(name.removeprefix(ENV_PREFIX), sorted(n.removeprefix(ENV_PREFIX) for n in names), 0.7)
    return f" (did you mean {ENV_PREFIX}{close}?)" if close else ""


CGROUP_V2_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")  # "<quota> <period>" in us, or "max <period>"
CGROUP_V1_CPU = Path("/sys/fs/cgroup/cpu")  # cpu.cfs_quota_us (-1: none) and cpu.cfs_period_us


def cgroup_cpu_limit() -> float | None:
    """The CPUs a cgroup quota allows this process (a container's `--cpus`, a Kubernetes CPU limit): quota / period
    from cgroup v2's cpu.max or v1's cfs files; None without a quota or where neither can be read."""
    try:
        quota, period = CGROUP_V2_CPU_MAX.read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int((CGROUP_V1_CPU / "cpu.cfs_quota_us").read_text())
        period = int((CGROUP_V1_CPU / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return quota / period if quota > 0 and period > 0 else None


def cpu_count() -> int:
    """The CPUs this process may run on (its affinity), at most its cgroup quota rounded up."""
    try:
        count = max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        count = max(1, os.cpu_count() or 1)
    limit = cgroup_cpu_limit()
    return count if limit is None else max(1, min(count, math.ceil(limit)))


def _default_concurrency() -> int:
    return max(1, cpu_count() // 2)


def _instance_id() -> str:
    """Each worker process draws its own: each is an instance of its own."""
    return f"{socket.gethostname()}-{secrets.token_hex(4)}"


class Settings(BaseSettings):
    """All knobs of the service. Field `x` is the variable `OCCUPANCY_X` (e.g. `max_voxels`: OCCUPANCY_MAX_VOXELS)
    and the serve flag `--x` (`--max-voxels`). `Settings(...)` reads its arguments only; `from_env` the environment.
    Frozen; a bad value raises SettingsError naming the variable."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True)

    model_dir: str | None = Field(None, description="exported model folder; unset: the shipped model")
    host: str = Field("127.0.0.1", description="bind address")
    port: int = Field(8000, ge=1, le=65535, description="port")
    workers: int = Field(1, ge=1, description="worker processes")
    concurrency: int = Field(
        default_factory=_default_concurrency,
        ge=1,
        description="inferences computed at once (default max(1, cpu_count() // 2): CPUs, at most the cgroup quota)",
    )
    threads: int = Field(
        default_factory=lambda data: max(1, cpu_count() // data["concurrency"]),
        ge=1,
        description="torch / onnxruntime threads per inference (default cpu_count() // concurrency)",
    )
    queue: int = Field(
        default_factory=lambda data: 2 * data["concurrency"],
        ge=0,
        description="requests waiting for a compute slot (default 2 * concurrency)",
    )
    precision: Literal[PRECISIONS] = Field("auto", description="of the renderer MLP")
    onnx_precision: Literal[ONNX_PRECISIONS] = Field(
        "auto", description="of the ONNX graphs (int8: the U-Net's int8 copy; auto: int8 where the model has it)"
    )
    api_key: str | None = Field(None, repr=False, description="the key clients send; never a flag")
    api_key_file: str | None = Field(
        None, description="file holding the API keys, one a line (or set OCCUPANCY_API_KEY to one key)"
    )
    max_body_bytes: int = Field(32 * MiB, ge=1, description="largest request body in bytes (default 32 MiB)")
    max_views: int = Field(
        EngineLimits.max_views, ge=1, le=EngineLimits.max_views, description="source views of one request"
    )
    max_image_pixels: int = Field(EngineLimits.max_image_pixels, ge=1, description="pixels of one source image")
    max_voxels: int = Field(EngineLimits.max_voxels, ge=1, description="voxels of one voxel grid output")
    max_points: int = Field(EngineLimits.max_points, ge=0, description="query points of one request")
    max_spheres: int = Field(EngineLimits.max_spheres, ge=0, description="collision spheres of one request")
    max_depth_pixels: int = Field(EngineLimits.max_depth_pixels, ge=1, description="pixels of all depth outputs")
    max_rgb_pixels: int = Field(
        EngineLimits.max_rgb_pixels, ge=1, description="depth pixels with rgb: true (each renders every ray sample)"
    )
    retry_after_s: int = Field(1, ge=1, description="Retry-After of a 503 at capacity, s")
    request_timeout_s: float = Field(
        5.0, gt=0, lt=DAY_S, description="deadline of a request from arrival (body, queue, compute), s; then 503"
    )
    stuck_ready_margin_s: float = Field(
        2.0, gt=0, lt=DAY_S, description="/readyz answers 503 while a slot is busy past the deadline by this much, s"
    )
    liveness_timeout_s: float = Field(
        default_factory=lambda data: max(60.0, 4 * data["request_timeout_s"]),
        gt=0,
        lt=DAY_S,
        description="/healthz answers 503 while a slot is busy this long, s (default max(60, 4 x deadline))",
    )
    max_connections: int = Field(
        64, ge=1, description="open connections and requests at once (uvicorn's limit_concurrency); then 503"
    )
    keep_alive_s: int = Field(5, ge=1, description="idle keep-alive connections are closed after this long, s")
    warmup: bool = Field(True, description="report ready only after a warm-up inference")
    log_level: Literal["debug", "info", "warning", "error", "critical"] = Field("info", description="log level")
    graceful_timeout_s: int = Field(
        30, ge=0, description="on SIGTERM, in-flight requests get this long, s; then the process exits"
    )
    max_scenes: int = Field(
        32, ge=0, description="scenes cached by POST /scenes at once; beyond, the least recently used is evicted"
    )
    max_scene_memory_bytes: int = Field(
        512 * MiB, ge=1, description="bytes of the cached scenes' volumes, views and grids; beyond, LRU eviction"
    )
    scene_ttl_s: float = Field(600.0, gt=0, lt=DAY_S, description="a cached scene expires this long after creation, s")
    instance_id: str = Field(
        default_factory=_instance_id,
        pattern=INSTANCE_ID_PATTERN,
        description="names this process in answers (X-Occupancy-Instance) (default host + a random id)",
    )

    def __init__(self, **values):
        try:
            super().__init__(**values)
        except ValidationError as e:
            # a default computed from a setting that failed is no problem of its own
            problems = [_describe(err) for err in e.errors() if err["type"] != "default_factory_not_called"]
            raise SettingsError("; ".join(problems)) from None

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings,)  # the environment only through from_env, so Settings(...) means what it says

    @field_validator("log_level", mode="before")
    @classmethod
    def _log_level_any_case(cls, value):
        return value.lower() if isinstance(value, str) else value

    @field_validator("api_key")
    @classmethod
    def _not_blank(cls, key: str | None) -> str | None:
        if key is not None and not key.strip():
            raise ValueError("is set but empty: unset it to serve without a key, or give a key")
        return key

    @model_validator(mode="after")
    def _liveness_after_readiness(self) -> Settings:
        if self.liveness_timeout_s <= self.request_timeout_s + self.stuck_ready_margin_s:
            raise ValueError(
                f"{ENV_PREFIX}LIVENESS_TIMEOUT_S ({self.liveness_timeout_s}) must exceed REQUEST_TIMEOUT_S + "
                f"STUCK_READY_MARGIN_S ({self.request_timeout_s + self.stuck_ready_margin_s})"
            )
        return self

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides) -> Settings:
        """The OCCUPANCY_* variables of `environ` (default: os.environ), then `overrides` (None: not given). An empty
        variable counts as unset, but an empty OCCUPANCY_API_KEY is an error. Any other OCCUPANCY_* variable
        (names case-insensitive) is an error too, since a misspelt one would leave its setting at the default (an
        OCCUPANCY_APIKEY, a server without a key), unless it is one of OTHER_VARIABLES or a Kubernetes service link's
        (SERVICE_LINK_VARIABLES)."""
        environ = os.environ if environ is None else environ
        names = {ENV_PREFIX + field.upper() for field in cls.model_fields}
        known = names | set(OTHER_VARIABLES)
        unknown = sorted(
            k
            for k in environ
            if k.upper().startswith(ENV_PREFIX)
            and k.upper() not in known
            and not SERVICE_LINK_VARIABLES.match(k.upper())
        )
        if unknown:
            raise SettingsError("; ".join(f"{k}: no such setting{_did_you_mean(k.upper(), names)}" for k in unknown))
        source = EnvSettingsSource(cls)
        source.env_vars = {k.lower(): v for k, v in environ.items()}  # case-insensitive, as for os.environ
        values = {k: v for k, v in source().items() if v != "" or k == "api_key"}
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def to_env(self) -> dict[str, str]:
        """The environment that reproduces these settings (for uvicorn worker processes); a drawn instance_id is
        left out, so that each worker draws its own."""
        out = {}
        for k, v in self.model_dump().items():
            if v is None or (k == "instance_id" and k not in self.model_fields_set):
                continue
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


def _describe(err: dict) -> str:
    """One pydantic error of Settings as `OCCUPANCY_NAME <problem>`."""
    kind, loc, ctx, got = err["type"], err["loc"], err.get("ctx", {}), err.get("input")
    if not loc:  # a check across settings: its message names them
        return err["msg"].removeprefix("Value error, ")
    name = ENV_PREFIX + str(loc[0]).upper()
    if kind == "extra_forbidden":
        return f"{name}: no such setting"
    if kind.endswith("_parsing") or kind.endswith("_type"):
        return f"{name}: cannot parse {got!r} as {kind.split('_')[0]}"
    if kind == "literal_error":
        return f"{name} must be {ctx['expected'].replace(chr(39), '')}, got {got!r}"
    bounds = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<=", "less_than": "<"}
    if kind in bounds:
        limit = next(v for k, v in ctx.items() if k in ("ge", "gt", "le", "lt"))
        return f"{name} must be {bounds[kind]} {limit}, got {got}"
    if kind == "string_pattern_mismatch":
        return f"{name} must match {ctx['pattern']}"
    return f"{name} {err['msg'].removeprefix('Value error, ')}"

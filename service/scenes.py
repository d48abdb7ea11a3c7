"""Encoded scenes cached by `POST /scenes`, for `POST /scenes/{id}/query` (encode once, query many).

Bounded by count (`max_scenes`), memory (`max_scene_memory_bytes`: every scene's volume and views plus the grids
its queries cached on it) and time (`scene_ttl_s` from creation). A new scene, or a query whose cached grids grow
a scene, evicts the least recently used others until both bounds hold again; a scene whose own cached grids would
pass the memory bound drops them (its next query recomputes them). A scene is scoped to the API key that created it
(`owner`, a digest of the key; None without keys): to any other key it does not exist.

Thread-safe: the event loop creates, finds and deletes scenes, the compute threads account cache growth. Queries on
one scene run one at a time (`CachedScene.lock`, taken inside the compute thread): an `EncodedScene` carries the
deadline, the timing and the caches of the request computing on it.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from datetime import UTC, datetime

from occupancy.engine import EncodedScene

SCENE_ID_BYTES = 16  # 32 hex digits: unguessable


@dataclass
class CachedScene:
    scene_id: str
    owner: str | None
    scene: EncodedScene
    frame: object  # what the adapter needs to answer in the creating request's frame (frame_id, transform)
    cameras: list[dict]  # the source views as understood, echoed by every query
    base_bytes: int  # the volume and the views
    created: float  # time.time()
    expires: float  # time.time()
    cache_bytes: int = 0  # grids cached by queries, as last measured
    last_used: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def memory_bytes(self) -> int:
        return self.base_bytes + self.cache_bytes

    @property
    def expires_at(self) -> str:
        """RFC 3339, UTC."""
        return datetime.fromtimestamp(self.expires, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class SceneStore:
    def __init__(self, max_scenes: int, max_bytes: int, ttl_s: float, clock=time.time):
        self.max_scenes = max_scenes
        self.max_bytes = max_bytes
        self.ttl_s = ttl_s
        self.clock = clock
        self._scenes: OrderedDict[str, CachedScene] = OrderedDict()  # least recently used first
        self._lock = threading.Lock()
        self.evicted = 0
        self.expired = 0

    def __len__(self) -> int:
        with self._lock:
            self._purge()
            return len(self._scenes)

    @property
    def memory_bytes(self) -> int:
        with self._lock:
            self._purge()
            return sum(s.memory_bytes for s in self._scenes.values())

    def add(self, owner: str | None, scene: EncodedScene, frame, cameras: list[dict], base_bytes: int) -> CachedScene:
        """Cache `scene`, evicting the least recently used scenes until it fits both bounds. The caller has
        checked that `base_bytes` alone fits (`fits`)."""
        now = self.clock()
        entry = CachedScene(
            secrets.token_hex(SCENE_ID_BYTES), owner, scene, frame, cameras, base_bytes, now, now + self.ttl_s
        )
        with self._lock:
            self._purge()
            self._evict_for(entry, new=True)
            self._scenes[entry.scene_id] = entry
        return entry

    def fits(self, nbytes: int) -> bool:
        return self.max_scenes >= 1 and nbytes <= self.max_bytes

    def get(self, scene_id: str, owner: str | None) -> CachedScene | None:
        """The scene, marked most recently used; None when unknown, expired, evicted or another key's."""
        with self._lock:
            self._purge()
            entry = self._scenes.get(scene_id)
            if entry is None or entry.owner != owner:
                return None
            entry.last_used = time.monotonic()
            self._scenes.move_to_end(scene_id)
            return entry

    def delete(self, scene_id: str, owner: str | None) -> bool:
        with self._lock:
            self._purge()
            entry = self._scenes.get(scene_id)
            if entry is None or entry.owner != owner:
                return False
            del self._scenes[scene_id]
            return True

    def account(self, entry: CachedScene, cache_bytes: int) -> bool:
        """Record the bytes `entry`'s queries have cached on it, evicting least recently used others until the
        memory bound holds. False when even alone it would not fit: the caller drops the scene's cache."""
        with self._lock:
            if entry.base_bytes + cache_bytes > self.max_bytes:
                entry.cache_bytes = 0
                return False
            entry.cache_bytes = cache_bytes
            if entry.scene_id in self._scenes:
                self._evict_for(entry, new=False)
            return True

    def _evict_for(self, entry: CachedScene, new: bool) -> None:
        """Evict the least recently used scenes other than `entry` until count and memory hold with it in."""

        def over() -> bool:
            count = len(self._scenes) + (1 if new else 0)
            total = sum(s.memory_bytes for s in self._scenes.values()) + (entry.memory_bytes if new else 0)
            return count > self.max_scenes or total > self.max_bytes

        for scene_id in list(self._scenes):
            if not over():
                break
            if scene_id != entry.scene_id:
                del self._scenes[scene_id]
                self.evicted += 1

    def _purge(self) -> None:
        now = self.clock()
        for scene_id in [k for k, s in self._scenes.items() if s.expires <= now]:
            del self._scenes[scene_id]
            self.expired += 1

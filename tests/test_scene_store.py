"""The scene store's bounds without a server: LRU by count and by memory, expiry on a fake clock, cache growth,
key scoping; the settings behind it (several API keys, the instance id) and the bounded metric labels."""

from __future__ import annotations

import pytest

from occupancy_service.metrics import ServiceMetrics
from occupancy_service.scenes import SceneStore
from occupancy_service.settings import Settings, SettingsError


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_lru_by_count_and_memory_and_expiry():
    clock = Clock()
    store = SceneStore(max_scenes=2, max_bytes=100, ttl_s=10, clock=clock)
    a = store.add(None, object(), "world", [], 40)
    b = store.add(None, object(), "world", [], 40)
    assert store.get(a.scene_id, None) is a  # a is now the most recently used
    c = store.add(None, object(), "world", [], 10)  # count: b goes
    assert store.get(b.scene_id, None) is None and len(store) == 2
    d = store.add(None, object(), "world", [], 60)  # memory: 40 + 10 + 60 > 100, the LRU (a) goes
    assert store.get(a.scene_id, None) is None and store.memory_bytes == 70
    assert store.account(d, 35) and store.get(c.scene_id, None) is None  # d's grids push c out
    assert not store.account(d, 50) and d.cache_bytes == 0  # alone over the bound: its cache is dropped
    assert d.expires_at.endswith("Z")
    clock.t += 10
    assert store.get(d.scene_id, None) is None and len(store) == 0 and store.memory_bytes == 0


def test_scoped_to_the_owner():
    store = SceneStore(4, 100, 10)
    s = store.add("key-a", object(), "world", [], 1)
    assert store.get(s.scene_id, "key-b") is None and store.get(s.scene_id, None) is None
    assert not store.delete(s.scene_id, "key-b")
    assert store.delete(s.scene_id, "key-a") and not store.delete(s.scene_id, "key-a")
    assert not store.fits(101) and store.fits(100) and not SceneStore(0, 100, 10).fits(1)


def test_several_keys_and_the_instance_id(tmp_path):
    p = tmp_path / "keys"
    p.write_text("one\n\n two \none\n")
    assert Settings(api_key_file=str(p)).resolved_api_keys() == ("one", "two")
    assert Settings(api_key="solo").resolved_api_keys() == ("solo",)
    generated = Settings()
    assert generated.instance_id and "OCCUPANCY_INSTANCE_ID" not in generated.to_env()  # each worker draws its own
    assert Settings(instance_id="pod-3").to_env()["OCCUPANCY_INSTANCE_ID"] == "pod-3"
    with pytest.raises(SettingsError, match="INSTANCE_ID"):
        Settings(instance_id="bad id")
    with pytest.raises(SettingsError, match="SCENE_TTL_S"):
        Settings(scene_ttl_s=0)
    assert Settings().limits_dict()["max_scenes"] == 32


def test_scene_routes_are_bounded_labels():
    label = ServiceMetrics.route_label
    assert label("/scenes") == "/scenes"
    assert label("/scenes/abc/query") == "/scenes/{id}/query" and label("/scenes/abc") == "/scenes/{id}"
    assert label("/scenes/a/b/query") == "other" and label("/scenes/a/other") == "other"

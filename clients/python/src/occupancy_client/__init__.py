"""Python client of the workspace-occupancy inference service.

    from occupancy_client import OccupancyClient, views_from_scene

    with OccupancyClient("http://localhost:8000") as client:
        result = client.occupancy(views_from_scene("data/sim/scene_0042"), voxels="all")
        print(result.grid.occupied.sum(), "occupied voxels")

Dependencies: httpx and numpy only (Pillow, optional, for JPEG encoding). The names below load on first use, so that
``import occupancy_client.protocol`` (the wire format, numpy only; the server imports it too) stays cheap.
"""

from importlib import import_module

from occupancy_client._version import __version__ as __version__

_EXPORTS = {
    "occupancy_client.client": ("AsyncOccupancyClient", "AsyncSceneHandle", "OccupancyClient", "SceneHandle"),
    "occupancy_client.core": ("Collision", "Esdf", "RetryPolicy", "Voxels"),
    "occupancy_client.errors": (
        "FieldError",
        "InvalidRequest",
        "OccupancyError",
        "Overloaded",
        "ProtocolError",
        "SceneNotFound",
        "ServerError",
        "TransportError",
        "Unauthorized",
    ),
    "occupancy_client.geometry": ("pose_warnings", "rodrigues"),
    "occupancy_client.protocol": ("STATE_FREE", "STATE_OCCUPIED", "STATE_UNKNOWN", "invert_pose", "look_at"),
    "occupancy_client.results": (
        "CollisionResult",
        "DepthMap",
        "DistanceField",
        "EsdfPoints",
        "Grid",
        "ModelInfo",
        "OccupancyResult",
        "PointCloud2",
        "SceneRef",
    ),
    "occupancy_client.views": ("Camera", "SceneInfo", "View", "read_scene", "views_from_scene"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted([*_MODULE_OF, "__version__"])


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'occupancy_client' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__

"""Python client of the workspace-occupancy inference service.

    from occupancy_client import OccupancyClient, views_from_scene

    with OccupancyClient("http://localhost:8000") as client:
        result = client.occupancy(views_from_scene("data/sim/scene_0042"), voxels="all")
        print(result.grid.occupied.sum(), "occupied voxels")

Dependencies: httpx and numpy only (Pillow, optional, for JPEG encoding).
"""

from occupancy_client._version import __version__
from occupancy_client.client import AsyncOccupancyClient, AsyncSceneHandle, OccupancyClient, SceneHandle
from occupancy_client.core import Collision, Esdf, RetryPolicy, Voxels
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
from occupancy_client.geometry import invert_pose, pose_warnings, rodrigues
from occupancy_client.results import (
    STATE_FREE,
    STATE_OCCUPIED,
    STATE_UNKNOWN,
    CollisionResult,
    DepthMap,
    DistanceField,
    EsdfPoints,
    Grid,
    ModelInfo,
    OccupancyResult,
    PointCloud2,
    SceneRef,
)
from occupancy_client.views import Camera, SceneInfo, View, read_scene, views_from_scene

__all__ = [
    "STATE_FREE",
    "STATE_OCCUPIED",
    "STATE_UNKNOWN",
    "AsyncOccupancyClient",
    "AsyncSceneHandle",
    "Camera",
    "Collision",
    "CollisionResult",
    "DepthMap",
    "DistanceField",
    "Esdf",
    "EsdfPoints",
    "FieldError",
    "Grid",
    "InvalidRequest",
    "ModelInfo",
    "OccupancyClient",
    "OccupancyError",
    "OccupancyResult",
    "Overloaded",
    "PointCloud2",
    "ProtocolError",
    "RetryPolicy",
    "SceneHandle",
    "SceneInfo",
    "SceneNotFound",
    "SceneRef",
    "ServerError",
    "TransportError",
    "Unauthorized",
    "View",
    "Voxels",
    "__version__",
    "invert_pose",
    "pose_warnings",
    "read_scene",
    "rodrigues",
    "views_from_scene",
]

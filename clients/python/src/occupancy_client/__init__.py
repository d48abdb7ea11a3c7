"""Python client of the workspace-occupancy inference service.

    from occupancy_client import OccupancyClient, views_from_scene

    with OccupancyClient("http://localhost:8000") as client:
        result = client.occupancy(views_from_scene("data/sim/scene_0042"), voxels="all")
        print(result.grid.occupied.sum(), "occupied voxels")

Dependencies: httpx and numpy only (Pillow, optional, for JPEG encoding).
"""

from occupancy_client._version import __version__
from occupancy_client.client import AsyncOccupancyClient, OccupancyClient
from occupancy_client.core import RetryPolicy, Voxels
from occupancy_client.errors import (
    FieldError,
    InvalidRequest,
    OccupancyError,
    Overloaded,
    ProtocolError,
    ServerError,
    TransportError,
    Unauthorized,
)
from occupancy_client.geometry import invert_pose, pose_warnings, rodrigues
from occupancy_client.results import (
    STATE_FREE,
    STATE_OCCUPIED,
    STATE_UNKNOWN,
    DepthMap,
    Grid,
    ModelInfo,
    OccupancyResult,
)
from occupancy_client.views import Camera, SceneInfo, View, read_scene, views_from_scene

__all__ = [
    "STATE_FREE",
    "STATE_OCCUPIED",
    "STATE_UNKNOWN",
    "AsyncOccupancyClient",
    "Camera",
    "DepthMap",
    "FieldError",
    "Grid",
    "InvalidRequest",
    "ModelInfo",
    "OccupancyClient",
    "OccupancyError",
    "OccupancyResult",
    "Overloaded",
    "ProtocolError",
    "RetryPolicy",
    "SceneInfo",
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

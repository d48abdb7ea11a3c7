"""The distance field, collision and voxel-format parts of the client: what goes over the wire and how both response
variants decode (httpx.MockTransport, no server)."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from client_fakes import OCTOMAP_BT

from occupancy_client import Collision, Esdf, OccupancyClient, PointCloud2, Voxels


def _body(recorder) -> dict:
    return json.loads(recorder.requests[-1].content)


def test_esdf_and_collision_request_shape(make_client, recorder, view):
    client = make_client(recorder)
    pts = np.array([[0.0, 0.0, 0.05], [0.1, 0.2, 0.1]], np.float32)
    client.occupancy(
        view,
        voxels=None,
        esdf=Esdf(
            encoding=("distance_f32",),
            bounds_min=(-0.1, -0.2, 0.0),
            bounds_max=(0.1, 0.2, 0.2),
            voxel_size=0.02,
            threshold=0.4,
            max_distance=0.15,
            unknown_as="free",
            points=pts,
        ),
        collision=np.array([[0.0, 0.0, 0.1, 0.02], [0.1, 0.0, 0.1, 0.05]]),
        upload="json",
    )
    req = recorder.requests[-1]
    assert req.headers["accept"] == "application/x-npz"  # an ESDF grid: npz, as for voxel grids
    out = _body(recorder)["outputs"]
    esdf = dict(out["esdf"])
    points = esdf.pop("points")
    assert esdf == {
        "encoding": ["distance_f32"],
        "bounds_min": [-0.1, -0.2, 0.0],
        "bounds_max": [0.1, 0.2, 0.2],
        "voxel_size": 0.02,
        "threshold": 0.4,
        "max_distance": 0.15,
        "unknown_as": "free",
    }
    assert points["dtype"] == "float32" and points["shape"] == [2, 3]
    assert np.array_equal(np.frombuffer(base64.b64decode(points["data"]), "<f4").reshape(2, 3), pts)
    assert out["collision"] == {
        "spheres": [{"center": [0.0, 0.0, 0.1], "radius": 0.02}, {"center": [0.1, 0.0, 0.1], "radius": 0.05}]
    }
    assert "voxels" not in out


def test_points_only_esdf_answers_in_json(make_client, recorder, view):
    client = make_client(recorder)
    r = client.occupancy(view, voxels=None, esdf=Esdf(encoding=(), points=[[0.25, 0, 0]]))
    assert recorder.requests[-1].headers["accept"] == "application/json" and r.format == "json"
    assert r.esdf.distance is None and r.esdf.gradient is None
    assert r.esdf.at_points.distance.tolist() == [np.float32(0.25)] and r.esdf.at_points.inside.tolist() == [True]


@pytest.mark.parametrize("fmt", ["json", "npz"])
def test_responses_decode(make_client, recorder, view, fmt):
    client = make_client(recorder)
    r = client.occupancy(
        view,
        voxels=Voxels(encoding=("state_u8", "occupied_points_pc2", "octomap_bt"), voxel_size=0.1),
        esdf=Esdf(voxel_size=0.02, max_distance=0.1, points=np.array([[0.3, 0, 0], [2.0, 0, 0]])),
        collision=Collision([[0.05, 0.0, 0.1], [-0.2, 0.0, 0.1]], [0.01, 0.02], unknown_as="free"),
        response_format=fmt,
    )
    assert r.format == fmt
    f = r.esdf
    assert f.shape == (6, 5, 4) and f.voxel_size == 0.02 and f.max_distance == 0.1 and f.unknown_as == "occupied"
    assert f.distance.dtype == np.float32 and f.distance.shape == (6, 5, 4)
    assert f.distance.reshape(-1)[1] == np.float32(1 / 1000 - 0.01)
    assert f.gradient.shape == (6, 5, 4, 3) and np.all(f.gradient[..., 0] == 1)
    assert f.at_points.distance.tolist() == [np.float32(0.3), np.float32(2.0)]
    assert f.at_points.inside.tolist() == [True, False] and f.at_points.gradient.shape == (2, 3)
    assert f.occupancy_grid["shape"] == [6, 5, 4] and f.centers().shape == (6, 5, 4, 3)
    c = r.collision
    np.testing.assert_allclose(c.clearance, [0.04, -0.22], atol=1e-6)
    assert c.colliding.tolist() == [False, True] and c.inside.tolist() == [True, True]
    assert c.voxel_size == 0.02 and c.unknown_as == "free" and c.max_distance == 0.1 and c.shape == (6, 5, 4)
    cloud = r.grid.pointcloud2
    assert isinstance(cloud, PointCloud2) and cloud.point_step == 16 and not cloud.is_bigendian
    pts = cloud.points
    assert pts.dtype.names == ("x", "y", "z", "alpha") and pts.dtype.itemsize == 16 and len(pts) == cloud.width
    np.testing.assert_allclose(cloud.xyz(), r.grid.occupied_points(), atol=1e-6)
    assert np.all(pts["alpha"] == np.float32(0.75))
    assert r.grid.octomap_bt == OCTOMAP_BT


def test_collision_defaults_follow_the_esdf(make_client, recorder, view):
    client = make_client(recorder)
    r = client.occupancy(view, voxels=None, esdf=Esdf(voxel_size=0.03), collision=(np.zeros((1, 3)), [0.01]))
    assert _body(recorder)["outputs"]["collision"] == {"spheres": [{"center": [0.0, 0.0, 0.0], "radius": 0.01}]}
    assert r.collision.voxel_size == 0.03  # the server's echo (the fake follows the documented rule)


def test_pointcloud2_honours_its_field_table():
    rows = np.zeros(3, [("x", ">f4"), ("pad", ">u4"), ("z", ">f8")])
    rows["x"], rows["z"] = [1, 2, 3], [4, 5, 6]
    cloud = PointCloud2(
        height=1,
        width=3,
        fields=[
            {"name": "x", "offset": 0, "datatype": 7, "count": 1},
            {"name": "z", "offset": 8, "datatype": 8, "count": 1},
        ],
        is_bigendian=True,
        point_step=16,
        row_step=48,
        is_dense=True,
        data=rows.tobytes(),
    )
    assert cloud.points["x"].tolist() == [1, 2, 3] and cloud.points["z"].tolist() == [4, 5, 6]
    with pytest.raises(ValueError, match="cannot hold"):
        _ = PointCloud2(1, 4, cloud.fields, True, 16, 64, True, rows.tobytes()).points


def test_client_side_validation(make_client, recorder, view):
    client: OccupancyClient = make_client(recorder)
    with pytest.raises(ValueError, match="esdf encoding"):
        Esdf(encoding=("sdf",))
    with pytest.raises(ValueError, match="unknown_as"):
        Esdf(unknown_as="maybe")
    with pytest.raises(ValueError, match="unknown_as"):
        Collision([[0, 0, 0]], [0.1], unknown_as="maybe")
    with pytest.raises(ValueError, match="centers"):
        Collision([[0, 0]], [0.1])
    with pytest.raises(ValueError, match="centers"):
        Collision(np.zeros((0, 3)), [])
    with pytest.raises(ValueError, match="x, y, z, radius"):
        client.occupancy(view, collision=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="esdf points"):
        client.occupancy(view, esdf=Esdf(points=np.zeros((2, 2))))
    with pytest.raises(TypeError):
        client.occupancy(view, esdf="yes")
    with pytest.raises(ValueError, match="unknown voxel encoding"):
        Voxels(encoding=("octomap_ot",))
    assert not recorder.requests
    assert Esdf() == Esdf(points=np.zeros((1, 3)))  # points are data, not part of the settings' equality
    client.occupancy(view, esdf=True, collision={"centers": [[0, 0, 0.1]], "radii": [0.02], "max_distance": 0.1})
    out = _body(recorder)["outputs"]
    assert out["esdf"] == {"encoding": ["distance_f32", "gradient_f32"]}
    assert out["collision"]["max_distance"] == 0.1

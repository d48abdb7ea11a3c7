"""The simulated rig: camera layout, and a sub-pixel check of TinyRenderer's projection against analytic shapes.

TinyRenderer with a symmetric frustum behaves like a pinhole with principal point (W/2, H/2 - 1), half a pixel
off the textbook (W/2 - 0.5, H/2 - 0.5). Cross-camera checks cannot see an offset this small, so these tests
compare rendered depth of the bare table with analytic ray/plane depth, and a sphere's image centroid with its
projected centre.
"""

from __future__ import annotations

import numpy as np
import pytest

from occupancy.camera import Camera
from occupancy.sim.rig import frustum_coverage, head_camera, load_rig, rig_cameras, rig_intrinsics, workspace_grid
from occupancy_client.protocol import look_at

pb = pytest.importorskip("pybullet")

from occupancy.sim import objects as so  # noqa: E402
from occupancy.sim.generate import build_table  # noqa: E402
from occupancy.sim.render import Lighting, render  # noqa: E402

RIG = load_rig()
NEAR, FAR = RIG["render"]["near"], RIG["render"]["far"]
LIGHT = Lighting((0.3, 0.2, 0.9), (1.0, 1.0, 1.0), 3.0, 0.6, 0.4, 0.0)
SIZES = [(384, 216, 65.0), (320, 240, 69.0)]


@pytest.fixture()
def client(tmp_path):
    cid = pb.connect(pb.DIRECT)
    yield cid
    pb.disconnect(cid)


def _with_principal_point(cam: Camera, cx: float, cy: float) -> Camera:
    K = cam.K.copy()
    K[0, 2], K[1, 2] = cx, cy
    return Camera(K, cam.width, cam.height, cam.T_world_cam)


def _plane_depth_error_mm(cam: Camera, depth: np.ndarray, table_min, table_max) -> float:
    """Median |rendered - analytic| z-depth (mm) over table-top pixels, analytic rays from `cam`."""
    o, d, zs = cam.rays()
    t = -o[:, 2] / d[:, 2]
    hit = o + t[:, None] * d
    on_top = np.all((hit[:, :2] > np.asarray(table_min) + 0.01) & (hit[:, :2] < np.asarray(table_max) - 0.01), axis=1)
    z = (t * zs).reshape(cam.height, cam.width)
    m = on_top.reshape(cam.height, cam.width) & (t.reshape(z.shape) > 0) & np.isfinite(depth)
    assert m.sum() > 0.3 * m.size
    return 1000 * float(np.median(np.abs(depth[m] - z[m])))


@pytest.mark.parametrize("width,height,hfov", SIZES)
def test_tilted_table_depth_matches_analytic_plane(client, tmp_path, width, height, hfov):
    build_table(client, RIG, np.random.default_rng(0), tmp_path)
    K = rig_intrinsics(RIG, width, height, hfov)
    assert (K[0, 2], K[1, 2]) == (width / 2, height / 2 - 1)
    # tilted and rolled, so that depth varies along both image axes
    cam = Camera(
        K, width, height, look_at(np.array([-0.5, 0.1, 0.5]), np.array([0.1, -0.05, 0.0]), up=np.array([0.0, 0.5, 1.0]))
    )
    _, depth, _ = render(client, cam, LIGHT, NEAR, FAR)
    t = RIG["table"]
    errors = {
        (dx, dy): _plane_depth_error_mm(
            _with_principal_point(cam, width / 2 + dx, height / 2 + dy), depth, t["top_min"], t["top_max"]
        )
        for dx in (-1.0, -0.5, 0.0, 0.5)
        for dy in (-1.5, -1.0, -0.5, 0.0)
    }
    best = min(errors, key=errors.get)
    assert best == (0.0, -1.0), errors
    assert errors[(0.0, -1.0)] < 0.05  # measured 0.0005 mm (float32 depth buffer)
    assert errors[(-0.5, -0.5)] > 0.5  # the textbook K is visibly off


@pytest.mark.parametrize("width,height,hfov", SIZES)
def test_sphere_centroid_is_the_principal_point(client, tmp_path, width, height, hfov):
    """A sphere centred on the optical axis (poles along it) images to a disk centred at (cx, cy)."""
    K = rig_intrinsics(RIG, width, height, hfov)
    T = look_at(np.array([-0.4, 0.2, 0.6]), np.array([0.1, 0.0, 0.0]), up=np.array([0.2, 0.3, 1.0]))
    cam = Camera(K, width, height, T)
    centre = cam.center_world + 0.6 * T[:3, 2]
    mesh = so.sphere_mesh(0.08, n_lat=48, n_lon=96).write_obj(tmp_path / "sphere.obj")
    vis = pb.createVisualShape(pb.GEOM_MESH, fileName=str(mesh), physicsClientId=client)
    q = _quat_from_matrix(T[:3, :3])  # sphere z (poles) = optical axis
    body = pb.createMultiBody(0, -1, vis, basePosition=centre.tolist(), baseOrientation=q, physicsClientId=client)
    _, _, seg = render(client, cam, LIGHT, NEAR, FAR)
    v, u = np.nonzero(seg == body)
    assert len(u) > 2000
    assert abs(u.mean() - K[0, 2]) < 0.05 and abs(v.mean() - K[1, 2]) < 0.05, (u.mean(), v.mean())
    assert abs(v.mean() - (height / 2 - 0.5)) > 0.4  # the textbook cy is off by half a pixel


def _quat_from_matrix(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()  # x, y, z, w


def test_rig_layout():
    cams = {sc.name: sc for sc in rig_cameras(RIG)}
    assert len(cams) == 48
    fwd = {p: head_camera(RIG, "head_rgbd", p).camera.T_world_cam[:3, 2] for p in (0, 7, 14)}
    assert fwd[0][1] < -0.3 and fwd[14][1] > 0.3 and abs(fwd[7][1]) < 1e-9 and fwd[7][0] > 0.5
    assert all(fwd[p][2] < -0.5 for p in fwd)  # looking down at the table
    for p in (0, 7, 14):
        left, right = cams[f"eye_left_{p:02d}"].camera, cams[f"eye_right_{p:02d}"].camera
        assert np.isclose(np.linalg.norm(left.center_world - right.center_world), 0.06)
        # the left eye is on the robot's left: +x of the right eye's optical frame points from left to right
        assert np.dot(right.center_world - left.center_world, right.T_world_cam[:3, 0]) > 0.059
    assert cams["eye_left_07"].camera.center_world[1] > 0
    head = cams["head_rgbd_07"].camera
    assert head.center_world[2] > cams["eye_left_07"].camera.center_world[2] + 0.02
    assert (head.width, head.height) == (320, 240) and (
        cams["eye_left_00"].camera.width,
        cams["eye_left_00"].camera.height,
    ) == (384, 216)


def test_rig_sees_the_workspace():
    grid = workspace_grid(RIG)
    c = grid.centers()
    objects = c[(np.abs(c[:, 0]) < 0.25) & (np.abs(c[:, 1]) < 0.35) & (c[:, 2] < 0.2)]
    cams = {sc.name: sc.camera for sc in rig_cameras(RIG)}
    for name in ("head_rgbd_07", "static_0", "static_1", "static_2"):
        assert frustum_coverage(cams[name], c).mean() > 0.95, name
    for name in ("eye_left_07", "eye_right_07"):
        assert frustum_coverage(cams[name], c).mean() > 0.85, name
        assert frustum_coverage(cams[name], objects).mean() > 0.99, name
    union = np.zeros(len(c), bool)
    for p in range(15):
        union |= frustum_coverage(cams[f"eye_left_{p:02d}"], c)
    assert union.mean() > 0.95

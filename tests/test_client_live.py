"""The Python client (clients/python) against the real service: `occupancy serve` in a subprocess (service_fixtures).

These check that the client and the server agree on the wire format (both body variants, both response variants,
both pose fields), on grid geometry, on errors (422 field names, 401, 413) and the request id.
"""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest
from service_fixtures import MODEL_DIR, TEST_API_KEY, free_port

from occupancy_client.protocol import look_at

oc = pytest.importorskip("occupancy_client", reason="the client is not installed: pip install -e clients/python")
from occupancy_client import (  # noqa: E402
    AsyncOccupancyClient,
    Camera,
    InvalidRequest,
    OccupancyClient,
    TransportError,
    Unauthorized,
    View,
    Voxels,
    invert_pose,
)
from occupancy_client import cli as client_cli  # noqa: E402

W, H = 96, 54
CENTRE = np.array([0.0, 0.0, 0.1])
EYES = [(-0.59, 0.03, 0.59), (-0.59, -0.03, 0.59)]


def _K(width=W, height=H, hfov_deg=65.0) -> np.ndarray:
    f = 0.5 * width / np.tan(np.deg2rad(hfov_deg / 2))
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2 - 1], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((MODEL_DIR / "manifest.json").read_text())


@pytest.fixture(scope="module")
def views() -> list[View]:
    rng = np.random.default_rng(7)
    return [
        View.from_array(
            rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            _K(),
            T_world_cam=look_at(np.array(e), CENTRE),
            name=f"eye_{i}",
        )
        for i, e in enumerate(EYES)
    ]


@pytest.fixture(scope="module")
def client(service_url):
    with OccupancyClient(service_url, timeout=300, retries=2) as c:
        c.wait_until_ready(timeout=120)
        yield c


VOX = Voxels(encoding=("state_u8", "alpha_f16", "visibility_u8", "occupied_points"), voxel_size=0.04)


@pytest.fixture(scope="module")
def full(client, views):
    """One request asking for everything, as npz and as JSON."""
    small = Camera(K=_K(48, 27), width=48, height=27, T_world_cam=look_at(np.array(EYES[0]), CENTRE), rgb=True)
    kw = dict(voxels=VOX, depth=[small], points=[[0.0, 0.0, 0.05], [1.0, 1.0, 1.0]], mesh=True)
    return client.occupancy(views, **kw), client.occupancy(views, **kw, response_format="json")


def test_ready_and_model(client, manifest):
    assert client.ready() and client.healthy()
    m = client.model()
    assert (m.name, m.version) == (manifest["name"], manifest["version"])
    assert m.bounds_min == tuple(manifest["workspace"]["bounds_min"])
    assert m.native_voxel_size == manifest["cost_volume_voxel_size"] and m.max_views >= 2
    assert m.limits["max_voxels"] > 0
    assert any(entry["rig_family_file"] for entry in m.accuracy)  # the held-out rigs' figures


def test_grid_geometry_and_echo(full, views, manifest):
    npz, js = full
    assert npz.format == "npz" and js.format == "json"
    for r in (npz, js):
        g = r.grid
        np.testing.assert_allclose(g.origin, manifest["workspace"]["bounds_min"])
        extent = np.asarray(manifest["workspace"]["bounds_max"]) - np.asarray(manifest["workspace"]["bounds_min"])
        assert g.voxel_size == 0.04 and g.shape == tuple(int(n) for n in np.ceil(extent / 0.04 - 1e-6))
        assert g.state.shape == g.alpha.shape == g.visibility.shape == g.shape
        assert g.state.dtype == np.uint8 and g.alpha.dtype == np.float16 and g.visibility.dtype == np.uint8
        assert set(np.unique(g.state)) <= {0, 1, 255}
        known = g.state != 255
        assert ((g.state == 1) != (g.alpha.astype(np.float32) >= g.threshold))[known].mean() < 1e-3
        np.testing.assert_allclose(r.camera_centers, EYES, atol=1e-9)
        assert [c.name for c in r.cameras] == ["eye_0", "eye_1"] and r.frame_id == "world"
        assert r.model["name"] == manifest["name"] and r.timing_ms["total"] > 0 and r.request_id
        # the server's occupied_points are the centres of the state == 1 voxels
        server_pts = g.occupied_points()
        g.points = None
        np.testing.assert_allclose(np.sort(server_pts, 0), np.sort(g.occupied_points(), 0), atol=1e-6)


def test_npz_equals_json(full):
    npz, js = full
    np.testing.assert_allclose(npz.grid.alpha.astype(np.float32), js.grid.alpha.astype(np.float32), atol=2e-3)
    assert (npz.grid.state != js.grid.state).mean() < 1e-3
    np.testing.assert_allclose(npz.depth[0].depth, js.depth[0].depth, atol=1e-3, equal_nan=True)
    assert npz.depth[0].rgb.shape == (27, 48, 3) and npz.depth[0].rgb.dtype == np.uint8
    assert npz.depth[0].depth.dtype == np.float32 and npz.depth[0].depth.shape == (27, 48)
    np.testing.assert_allclose(npz.alpha_at_points, js.alpha_at_points, atol=2e-3)
    assert npz.points_inside.tolist() == js.points_inside.tolist() == [True, False]
    assert npz.mesh_ply.startswith(b"ply") and js.mesh_ply.startswith(b"ply")


def test_multipart_and_t_cam_world_give_the_same_answer(client, views, full):
    flipped = [
        View(image=v.image, K=v.K, width=v.width, height=v.height, T_cam_world=invert_pose(v.T_world_cam), name=v.name)
        for v in views
    ]
    r = client.occupancy(flipped, voxels=VOX, upload="multipart", request_id="client-live-mp-1")
    assert r.request_id == "client-live-mp-1"
    assert [c.pose_given for c in r.cameras] == ["T_cam_world", "T_cam_world"]
    np.testing.assert_allclose(r.camera_centers, EYES, atol=1e-9)
    np.testing.assert_allclose(r.grid.alpha.astype(np.float32), full[0].grid.alpha.astype(np.float32), atol=2e-3)


def _smooth_texture(seed: int) -> np.ndarray:
    """RGB uint8 (H, W, 3): blurred noise, a texture JPEG keeps to a few grey levels (noise it would not)."""
    noise = np.random.default_rng(seed).uniform(0, 255, (H, W, 3)).astype(np.float32)
    return np.clip((cv2.GaussianBlur(noise, (0, 0), 4.0) - 127.5) * 8 + 127.5, 0, 255).astype(np.uint8)


def test_jpeg_views_get_the_answer_of_their_decoded_pixels(client, views):
    """JPEG views are answered as the pixels they decode to (the server decodes with cv2, as here): the answer equals
    the answer to those pixels sent as PNG. JPEG loss (a few grey levels on a smooth texture) moves the answer from
    the original pixels' by little, though not by nothing."""
    pytest.importorskip("PIL")
    vox = Voxels(encoding=("state_u8", "alpha_f16"), voxel_size=0.04)
    rgbs = [_smooth_texture(i) for i in range(len(views))]
    jpeg = [
        View.from_array(rgb, _K(), T_world_cam=v.T_world_cam, format="jpeg", quality=90)
        for rgb, v in zip(rgbs, views, strict=True)
    ]
    assert all(v.media_type == "image/jpeg" and v.image.startswith(b"\xff\xd8\xff") for v in jpeg)
    decoded = [
        cv2.cvtColor(cv2.imdecode(np.frombuffer(v.image, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for v in jpeg
    ]
    loss = [np.abs(d.astype(int) - rgb.astype(int)) for d, rgb in zip(decoded, rgbs, strict=True)]
    assert all(0 < e.mean() < 4 for e in loss), [e.mean() for e in loss]

    def png_answer(rgb_images):
        sent = [View.from_array(rgb, _K(), T_world_cam=v.T_world_cam) for rgb, v in zip(rgb_images, views, strict=True)]
        return client.occupancy(sent, voxels=vox).grid

    got = client.occupancy(jpeg, voxels=vox).grid
    as_png = png_answer(decoded)
    np.testing.assert_array_equal(got.state, as_png.state)
    np.testing.assert_allclose(got.alpha.astype(np.float32), as_png.alpha.astype(np.float32), atol=1e-3)
    original = png_answer(rgbs)
    change = np.abs(got.alpha.astype(np.float32) - original.alpha.astype(np.float32))
    assert 0 < change.max() and change.mean() < 0.02
    assert (got.state != original.state).mean() < 0.02


def test_invalid_pose_is_a_422_naming_the_field(client, views):
    T = views[1].T_world_cam.copy()
    T[:3, :3] *= 1.1  # not a rotation
    bad = View(image=views[1].image, K=views[1].K, width=W, height=H, T_world_cam=T)
    with pytest.raises(InvalidRequest) as info:
        client.occupancy([views[0], bad], request_id="client-live-422")
    e = info.value
    assert e.status_code == 422 and e.request_id == "client-live-422"
    assert e.fields == ["views[1].T_world_cam"] and "orthonormal" in str(e)
    with pytest.raises(InvalidRequest) as info:
        client.occupancy(views, voxels=Voxels(voxel_size=0.001))
    assert info.value.fields == ["outputs.voxels.voxel_size"]
    with pytest.raises(InvalidRequest) as info:
        client.occupancy(views, frame_id="map")
    assert info.value.fields == ["frame_id"]


def test_auth_and_body_limit(strict_server, views):
    with OccupancyClient(strict_server.url, retries=0) as c:
        assert c.ready()  # /readyz stays open
        with pytest.raises(Unauthorized) as info:
            c.model()
        assert info.value.status_code == 401 and info.value.fields == ["Authorization"]
    with OccupancyClient(strict_server.url, api_key="wrong", retries=0) as c, pytest.raises(Unauthorized):
        c.occupancy(views, voxels=Voxels(voxel_size=0.04))
    with OccupancyClient(strict_server.url, api_key=TEST_API_KEY, retries=0, timeout=300) as c:
        assert c.model().limits["max_body_bytes"] == 1024 * 1024
        r = c.occupancy(views, voxels=Voxels(voxel_size=0.04))
        assert r.grid is not None
        noise = np.random.default_rng(3).integers(0, 256, (700, 700, 3), dtype=np.uint8)  # ~1.5 MB PNG
        big = View.from_array(noise, _K(700, 700), T_world_cam=views[0].T_world_cam)
        with pytest.raises(InvalidRequest) as info:
            c.occupancy(big, upload="json")
        assert info.value.status_code == 413 and info.value.fields == ["body"]


def test_async_client_gets_the_sync_clients_answers(client, service_url, views):
    """The async client's answers to concurrent requests are the sync client's answer to the same request, and its
    /model is the sync client's."""
    vox = Voxels(encoding=("state_u8", "alpha_f16"), voxel_size=0.04)
    sync = client.occupancy(views, voxels=vox, points=[[0.0, 0.0, 0.05]])

    async def go():
        async with AsyncOccupancyClient(service_url, timeout=300) as c:
            await c.wait_until_ready(30)
            m = await c.model()
            r = await asyncio.gather(
                *[c.occupancy(views, voxels=vox, points=[[0.0, 0.0, 0.05]], request_id=f"async-{i}") for i in range(2)]
            )
            return m, r

    m, results = asyncio.run(go())
    assert (m.name, m.version, m.limits) == (client.model().name, client.model().version, client.model().limits)
    assert [r.request_id for r in results] == ["async-0", "async-1"]
    for r in results:
        assert r.grid.shape == sync.grid.shape and r.grid.voxel_size == sync.grid.voxel_size
        np.testing.assert_allclose(r.grid.origin, sync.grid.origin)
        np.testing.assert_allclose(r.grid.alpha.astype(np.float32), sync.grid.alpha.astype(np.float32), atol=2e-3)
        assert (r.grid.state != sync.grid.state).mean() < 1e-3
        np.testing.assert_allclose(r.alpha_at_points, sync.alpha_at_points, atol=2e-3)
        np.testing.assert_allclose(r.camera_centers, sync.camera_centers, atol=1e-9)


def test_connection_refused_is_a_transport_error():
    with OccupancyClient(f"http://127.0.0.1:{free_port()}", retries=1, backoff=0.01, timeout=5) as c:
        assert not c.ready()
        with pytest.raises(TransportError):
            c.model()


def _write_scene(root, views, invert: bool = False):
    (root / "rgb").mkdir(parents=True)
    cams = []
    for v in views:
        (root / "rgb" / f"{v.name}.png").write_bytes(v.image)
        T = invert_pose(v.T_world_cam) if invert else v.T_world_cam
        cams.append(
            {
                "name": v.name,
                "role": "eye_left",
                "head_pose": 7,
                "K": v.K.tolist(),
                "width": v.width,
                "height": v.height,
                "T_world_cam": T.tolist(),
            }
        )
    ws = {"bounds_min": [-0.3, -0.4, 0.0], "bounds_max": [0.3, 0.4, 0.3], "voxel_size": 0.01}
    (root / "cameras.json").write_text(json.dumps({"workspace": ws, "cameras": cams}))
    return root


def test_cli_against_the_server(service_url, views, tmp_path, capsys):
    scene = _write_scene(tmp_path / "scene", views)
    out = tmp_path / "out"
    assert (
        client_cli.main([str(scene), "--url", service_url, "--out", str(out), "--voxel-size", "0.04", "--no-mesh"]) == 0
    )
    captured = capsys.readouterr()
    assert "occupied voxels" in captured.out and "WARNING" not in captured.err
    with np.load(out / "occupancy.npz") as z:
        assert z["state"].ndim == 3 and float(z["voxel_size"]) == 0.04
    mm = cv2.imread(str(out / "depth" / "eye_0.png"), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and mm.shape == (H, W)
    # the same scene with COLMAP-style extrinsics written into T_world_cam: the client says so
    bad = _write_scene(tmp_path / "bad", views, invert=True)
    assert (
        client_cli.main(
            [
                str(bad),
                "--url",
                service_url,
                "--out",
                str(tmp_path / "o2"),
                "--voxel-size",
                "0.04",
                "--no-mesh",
                "--depth-cameras",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert err.count("WARNING") == 2 and "inverted" in err


@pytest.mark.parametrize(
    "encodings", [["occupied_points"], ["octomap_bt"], ["state_u8", "octomap_bt", "occupied_points_pc2"]]
)
def test_cli_writes_every_encoding_it_offers(service_url, views, tmp_path, capsys, encodings):
    """Without state or alpha the summary counts the listed points; the OctoMap and the PointCloud2 are written."""
    scene = _write_scene(tmp_path / "scene", views)
    out = tmp_path / "out"
    args = [
        str(scene),
        "--url",
        service_url,
        "--out",
        str(out),
        "--voxel-size",
        "0.05",
        "--no-mesh",
    ]  # OctoMap's lattice
    assert client_cli.main([*args, "--depth-cameras", "--encoding", *encodings]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "occupancy.npz") as z:
        if "occupied_points" in encodings:
            assert z["occupied_points"].shape[1] == 3 and summary["occupied_voxels"] == len(z["occupied_points"])
        if "occupied_points_pc2" in encodings:
            assert z["occupied_points_pc2_xyz"].shape == (int((z["state"] == 1).sum()), 3)
            assert z["occupied_points_pc2_alpha"].min() >= 0.5
    if "octomap_bt" in encodings:
        assert "occupancy.bt" in summary["files"] and (out / "occupancy.bt").read_bytes().startswith(b"# Octomap")
    assert ("occupied voxels" in capsys.readouterr().out) == ("octomap_bt" not in encodings[:1])


def _perturbed_lmr_views(sim_dataset) -> tuple[list[View], list[np.ndarray]]:
    """The left eye at three head poses of a simulated scene, each pose off by 2 mm / 0.3 deg; and the given poses."""
    from occupancy.camera import pose_error
    from occupancy.data import Scene, setting_cameras

    scene = Scene.load(sim_dataset / "scene_0000")
    rng = np.random.default_rng(11)
    out, given = [], []
    for name in setting_cameras(scene, "left_lmr"):
        camera = scene.camera(name)
        T = camera.T_world_cam @ pose_error(rng, 0.002, 0.3)
        out.append(View.from_file(sim_dataset / "scene_0000" / "rgb" / f"{name}.png", camera.K, T_world_cam=T))
        given.append(T)
    return out, given


def test_pose_refinement_over_http_reports_and_uses_the_corrections(client, sim_dataset):
    views, given = _perturbed_lmr_views(sim_dataset)
    plain = client.occupancy(views, voxels=None, points=[[0.0, 0.0, 0.05]])
    refined = client.occupancy(views, voxels=None, points=[[0.0, 0.0, 0.05]], pose_refinement=True)
    assert all(c.pose_refinement is None for c in plain.cameras)
    assert "pose_refinement" not in plain.timing_ms and refined.timing_ms["pose_refinement"] > 0
    for echo, T in zip(refined.cameras, given, strict=True):
        r = echo.pose_refinement
        assert r.status == "refined" and r.refined and r.matches >= 30 and 0 <= r.residual_px < 0.5
        np.testing.assert_allclose(echo.T_world_cam, T @ r.T_given_refined, atol=1e-9)
        assert r.translation_m == pytest.approx(np.linalg.norm(r.T_given_refined[:3, 3]))
        assert 0 < r.rotation_deg < 1.0
    assert all(echo.pose_refinement.plane_matches is None for echo in refined.cameras)
    loose = client.occupancy(views, voxels=None, points=[[0.0, 0.0, 0.05]], pose_refinement={"rotation_sigma_deg": 0.6})
    assert all(c.pose_refinement.status == "refined" for c in loose.cameras)
    on_table = client.occupancy(
        views, voxels=None, points=[[0.0, 0.0, 0.05]], pose_refinement={"table_plane": [0.0, 0.0, 2.0, 0.0]}
    )
    for echo in on_table.cameras:  # the simulated table top: z = 0 of the world
        r = echo.pose_refinement
        assert r.status == "refined" and r.refined and 30 <= r.plane_matches <= r.matches
    with client.create_scene(views, pose_refinement=True) as scene:
        answer = scene.query(points=[[0.0, 0.0, 0.05]])
    for a, b in zip(answer.cameras, refined.cameras, strict=True):
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-12)
    np.testing.assert_allclose(answer.alpha_at_points, refined.alpha_at_points, atol=1e-6)


@pytest.mark.parametrize(
    ("refinement", "field"),
    [
        ({"rotation_sigma_deg": 5.0}, "pose_refinement.rotation_sigma_deg"),
        ({"position_sigma_m": 0.0}, "pose_refinement.position_sigma_m"),
        ({"position_sigma_m": 0.5}, "pose_refinement.position_sigma_m"),
        ({"sigma": 0.1}, "pose_refinement.sigma"),
        ({"table_plane": [0.0, 0.0, 0.0, 1.0]}, "pose_refinement.table_plane"),
        ({"table_plane": [0.0, 0.0, 1.0]}, "pose_refinement.table_plane"),
        ({"table_plane": [0.0, 0.0, 1.0, 5000.0]}, "pose_refinement.table_plane[3]"),
    ],
)
def test_a_bad_pose_refinement_is_a_422_naming_the_field(client, views, refinement, field):
    with pytest.raises(InvalidRequest) as info:
        client.occupancy(views, voxels=None, points=[[0.0, 0.0, 0.05]], pose_refinement=refinement)
    assert field in [e.field for e in info.value.errors], info.value.errors

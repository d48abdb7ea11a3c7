"""View construction: poses (exactly one, keyword-only), images (arrays, files, scene folders), OpenCV extrinsics."""

from __future__ import annotations

import numpy as np
import pytest
from client_fakes import CENTRE, EYE, K

from occupancy_client import Camera, View, invert_pose, look_at, read_scene, rodrigues, views_from_scene
from occupancy_client.encoding import encode_png

cv2 = pytest.importorskip("cv2")


def test_exactly_one_pose(rgb):
    T = look_at(EYE, CENTRE)
    with pytest.raises(ValueError, match="exactly one.*got both"):
        View.from_array(rgb, K, T_world_cam=T, T_cam_world=invert_pose(T))
    with pytest.raises(ValueError, match="exactly one.*got neither"):
        View.from_array(rgb, K)
    with pytest.raises(TypeError):
        View.from_array(rgb, K, T)  # the pose is keyword-only: never ambiguous
    with pytest.raises(TypeError):
        Camera(K, 48, 27, T)


def test_pose_either_way_gives_the_same_camera(rgb):
    T = look_at(EYE, CENTRE)
    a = View.from_array(rgb, K, T_world_cam=T)
    b = View.from_array(rgb, K, T_cam_world=invert_pose(T))
    np.testing.assert_allclose(a.pose_world_cam, b.pose_world_cam, atol=1e-12)
    assert "T_world_cam" in a.camera_fields() and "T_cam_world" not in a.camera_fields()
    assert "T_cam_world" in b.camera_fields() and "T_world_cam" not in b.camera_fields()


def test_bad_shapes_are_caught_client_side(rgb):
    with pytest.raises(ValueError, match="K must be a 3x3"):
        View.from_array(rgb, np.eye(4), T_world_cam=np.eye(4))
    with pytest.raises(ValueError, match="T_world_cam must be a 4x4"):
        View.from_array(rgb, K, T_world_cam=np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        View.from_array(rgb, K, T_world_cam=np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="RGB uint8"):
        View.from_array(rgb.astype(np.float32), K, T_world_cam=np.eye(4))
    with pytest.raises(ValueError, match="4, 5 or 8"):
        View.from_array(rgb, K, T_world_cam=np.eye(4), distortion=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="declares width=40"):
        View(image=encode_png(rgb), K=K, width=40, height=27, T_world_cam=np.eye(4))


@pytest.mark.parametrize("width", [True, "48", 48.5, 0, None])
def test_an_image_size_that_is_not_a_positive_integer_is_refused(width):
    with pytest.raises(ValueError, match="width must be a positive integer"):
        Camera(K=K, width=width, height=27, T_world_cam=np.eye(4))


def test_from_array_png_is_lossless_and_bgr_flag(rgb):
    v = View.from_array(rgb, K, T_world_cam=np.eye(4))
    assert v.media_type == "image/png" and (v.width, v.height) == (48, 27)
    dec = cv2.cvtColor(cv2.imdecode(np.frombuffer(v.image, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(dec, rgb)
    v_bgr = View.from_array(rgb[..., ::-1].copy(), K, T_world_cam=np.eye(4), bgr=True)
    assert v_bgr.image == v.image


def test_from_array_jpeg(rgb):
    pytest.importorskip("PIL")
    v = View.from_array(rgb, K, T_world_cam=np.eye(4), format="jpeg", quality=70)
    assert v.media_type == "image/jpeg" and v.image[:2] == b"\xff\xd8"


def test_from_file_sends_bytes_as_is(tmp_path, rgb):
    path = tmp_path / "img.jpg"
    ok, buf = cv2.imencode(".jpg", rgb)
    assert ok
    path.write_bytes(buf.tobytes())
    v = View.from_file(path, K, T_cam_world=np.eye(4))
    assert v.image == buf.tobytes() and v.media_type == "image/jpeg" and (v.width, v.height) == (48, 27)
    assert v.name == "img"


def test_from_scene(scene_dir):
    views = views_from_scene(scene_dir)  # default: eye_left_07 + eye_right_07
    assert [v.name for v in views] == ["eye_left_07", "eye_right_07"]
    assert views[0].image == (scene_dir / "rgb" / "eye_left_07.png").read_bytes()
    info = read_scene(scene_dir)
    np.testing.assert_allclose(views[1].T_world_cam, info.cameras["eye_right_07"].T_world_cam)
    one = View.from_scene(scene_dir, "eye_right_07")
    assert one.image == views[1].image
    with pytest.raises(KeyError, match="no camera 'eye_left_99'"):
        View.from_scene(scene_dir, "eye_left_99")
    assert info.find("eye_left") == ["eye_left_07"]
    cam = info.camera("eye_left_07", rgb=True)
    assert cam.rgb and cam.depth_fields()["rgb"] is True


def test_from_scene_names_the_missing_file(scene_dir):
    (scene_dir / "rgb" / "eye_left_07.png").unlink()
    with pytest.raises(ValueError, match=r"eye_left_07\.png: missing"):
        views_from_scene(scene_dir, ["eye_left_07"])
    with pytest.raises(ValueError, match="cameras.json: missing"):
        read_scene(scene_dir / "nope")


@pytest.mark.parametrize("rvec", [[0.0, 0.0, 0.0], [0.1, -0.2, 0.3], [np.pi, 0.0, 0.0], [1e-9, 0, 0], [2.0, 1.0, -0.5]])
def test_rodrigues_matches_cv2(rvec):
    np.testing.assert_allclose(rodrigues(rvec), cv2.Rodrigues(np.asarray(rvec, float))[0], atol=1e-9)


def test_from_opencv_projects_like_cv2(rgb):
    # a camera solved by OpenCV: rvec/tvec map world -> camera
    T_wc = look_at(EYE, CENTRE)
    T_cw = invert_pose(T_wc)
    rvec = cv2.Rodrigues(T_cw[:3, :3])[0].ravel()
    tvec = T_cw[:3, 3]
    dist = np.array([0.01, -0.002, 0.0, 0.0])
    v = View.from_opencv(rgb, K, dist, rvec, tvec)
    assert v.T_world_cam is None
    np.testing.assert_allclose(v.T_cam_world, T_cw, atol=1e-9)
    pts = np.array([[0.0, 0.0, 0.1], [0.1, -0.1, 0.05], [-0.1, 0.2, 0.0]])
    uv_cv2 = cv2.projectPoints(pts, rvec, tvec, K, None)[0].reshape(-1, 2)
    cam = (v.T_cam_world @ np.c_[pts, np.ones(3)].T)[:3].T
    uv = (K @ (cam / cam[:, 2:]).T)[:2].T
    np.testing.assert_allclose(uv, uv_cv2, atol=1e-6)
    np.testing.assert_allclose(v.distortion, dist)
    # a path or raw bytes work too, and OpenCV's empty distortion means none
    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    assert View.from_opencv(buf.tobytes(), K, np.zeros((1, 0)), rvec, tvec).distortion is None

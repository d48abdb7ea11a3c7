"""The simulated dataset: layout, geometric consistency between cameras, depth vs ground truth,
empty-scene compositing, determinism, bad-input errors and the GT depth oracle."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from occupancy.data import DataError, Scene, SettingUnavailable, load_dataset, load_split, setting_cameras
from occupancy.evaluate import StereoSGBMPredictor
from occupancy.sim.generate import generate_scene, split_names
from occupancy.sim.oracle import render_depth_from_labels
from occupancy.sim.rig import load_rig, rig_cameras

pytest.importorskip("pybullet")

RGBD_TARGETS = ("head_rgbd_07", "static_0", "static_1", "static_2")


@pytest.fixture(scope="module")
def scenes(sim_dataset) -> list[Scene]:
    split = load_split(sim_dataset)
    return [Scene.load(sim_dataset / n) for n in split["train"] + split["eval"]]


def test_layout_and_split(sim_dataset, scenes):
    split = json.loads((sim_dataset / "split.json").read_text())
    assert split == {"train": ["scene_0000", "scene_0001"], "eval": ["scene_0002"]}
    assert split_names([f"s{i}" for i in range(60)])["train"] == [f"s{i}" for i in range(40)]
    assert len(load_dataset(sim_dataset, "train")) == 2
    rig = load_rig()
    for scene in scenes:
        assert list(scene.cameras) == [sc.name for sc in rig_cameras(rig)]
        assert len(scene.cameras) == 48 and scene.num_head_poses == 15
        assert scene.find("static_rgbd") == ["static_0", "static_1", "static_2"]
        assert scene.cameras["eye_left_03"].role == "eye_left" and scene.cameras["eye_left_03"].head_pose == 3
        assert scene.cameras["static_1"].head_pose is None
        labels, grid = scene.gt_labels()
        assert labels.shape == (60, 80, 30) and labels.dtype == np.uint8
        assert grid.bounds_min == scene.grid.bounds_min and grid.voxel_size == 0.01
        assert len(scene.objects) == 5
        assert set(np.unique(labels)) <= set(range(len(scene.objects) + 1))
        for name in scene.cameras:
            assert (scene.root / "seg" / f"{name}.png").exists() and (scene.root / "depth" / f"{name}.png").exists()
        for k, obj in enumerate(scene.objects, start=1):
            assert obj["label"] == k and (labels == k).sum() > 0, obj


def test_cross_camera_depth_consistency(scenes):
    """head_rgbd_07 depth, back-projected and projected into each static camera, agrees where visible there."""
    for scene in scenes:
        src = scene.camera("head_rgbd_07")
        d = scene.depth("head_rgbd_07").reshape(-1)
        uv = src.pixel_grid()
        ok = np.isfinite(d)
        pts = src.backproject(uv[ok], d[ok])
        for name in ("static_0", "static_1", "static_2"):
            cam = scene.camera(name)
            zs = scene.depth(name)
            puv, z = cam.project(pts)
            iu, iv = np.round(puv[:, 0]), np.round(puv[:, 1])
            inb = (z > 0) & (iu >= 0) & (iu < cam.width) & (iv >= 0) & (iv < cam.height)
            z_static = zs[iv[inb].astype(int), iu[inb].astype(int)]
            zp = z[inb]
            visible = np.isfinite(z_static) & (zp <= z_static + 0.01)
            agree = np.abs(zp - z_static) < 0.01
            frac = (agree & visible).sum() / visible.sum()
            assert visible.sum() > 10000, (scene.root, name)
            assert frac >= 0.95, (scene.root, name, frac)


def test_depth_of_object_pixels_lies_in_gt(scenes):
    """Back-projected object pixels (by seg) fall in, or within one voxel of, that object's GT voxels."""
    for scene in scenes:
        labels, grid = scene.gt_labels()
        dilated = {
            k: ndimage.binary_dilation(labels == k, np.ones((3, 3, 3), bool)) for k in range(1, len(scene.objects) + 1)
        }
        for name in RGBD_TARGETS + ("eye_left_07", "eye_right_00"):
            cam, d, seg = scene.camera(name), scene.depth(name).reshape(-1), scene.seg(name).reshape(-1)
            m = (seg > 0) & np.isfinite(d)
            pts = cam.backproject(cam.pixel_grid()[m], d[m])
            idx, inside = grid.world_to_index(pts)
            hits = np.zeros(len(pts), bool)
            for k, dil in dilated.items():
                sel = inside & (seg[m] == k)
                i = idx[sel]
                hits[sel] = dil[i[:, 0], i[:, 1], i[:, 2]]
            assert m.sum() > 500, (scene.root, name)
            assert hits.mean() >= 0.95, (scene.root, name, hits.mean())


def test_empty_image_equals_scene_image_off_objects(scenes):
    """Exact equality (no tolerance): without cast shadows objects change no table pixel."""
    for scene in scenes:
        for name in scene.cameras:
            off = scene.seg(name) == 0
            rgb, empty = scene.rgb(name), scene.empty(name)
            assert np.array_equal(rgb[off], empty[off]), (scene.root, name)
            assert (~off).sum() > 0, (scene.root, name)
            assert np.any(rgb[~off] != empty[~off]), (scene.root, name)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic(sim_dataset, tmp_path):
    """Same seed -> byte-identical files, whatever the process, scene count or worker count.

    Scene 2 is rendered again in this process (the fixture rendered it in a worker process, alongside others)."""
    generate_scene(tmp_path, 2, 0, load_rig(), preview=False)
    again = _files(tmp_path / "scene_0002")
    first = _files(sim_dataset / "scene_0002")
    assert len(first) == 4 * 48 + 2
    assert again.keys() == first.keys()
    assert [k for k in first if first[k] != again[k]] == []


def test_fixed_rig_scene_is_pinned(sim_dataset):
    """The shipped rig's scene 0 at seed 0 is the one every earlier release rendered, byte for byte (digests taken
    before rig families existed; pybullet 3.2.7 on x86-64). A change here changes every default dataset."""
    import hashlib

    digest = lambda name: hashlib.sha256((sim_dataset / "scene_0000" / name).read_bytes()).hexdigest()  # noqa: E731
    assert digest("cameras.json") == "84e024ab7d613115a2cbdbdfb0c839ba329cdd80ca5f1d1cc9cbb2abf7e4b56b"
    assert digest("rgb/eye_left_07.png") == "7a48bc373d1c7f7f7092b09d1a4b0c5df0aeaf3dd291ebfe9d0aa320ec68b2e1"
    assert not (sim_dataset / "scene_0000" / "rig.json").exists()  # only rig-family scenes carry their rig


def test_bad_input_names_the_file(sim_dataset, tmp_path):
    src = sim_dataset / "scene_0001"

    broken = shutil.copytree(src, tmp_path / "missing_rgb")
    (broken / "rgb" / "eye_left_04.png").unlink()
    with pytest.raises(DataError, match="missing_rgb/rgb/eye_left_04.png"):
        Scene.load(broken)

    broken = shutil.copytree(src, tmp_path / "wrong_size")
    img = cv2.imread(str(broken / "depth" / "static_2.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(broken / "depth" / "static_2.png"), cv2.resize(img, (160, 120)))
    with pytest.raises(DataError, match="wrong_size/depth/static_2.png.*160x120"):
        Scene.load(broken)

    broken = shutil.copytree(src, tmp_path / "non_rigid")
    meta = json.loads((broken / "cameras.json").read_text())
    T = np.array(meta["cameras"][5]["T_world_cam"])
    T[:3, :3] *= 1.05
    meta["cameras"][5]["T_world_cam"] = T.tolist()
    (broken / "cameras.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=r"non_rigid/cameras.json: cameras\[5\]\.T_world_cam.*orthonormal"):
        Scene.load(broken)


def _with_camera_edit(src, dst, edit):
    broken = shutil.copytree(src, dst)
    meta = json.loads((broken / "cameras.json").read_text())
    edit(meta["cameras"])
    (broken / "cameras.json").write_text(json.dumps(meta))
    return broken


@pytest.mark.parametrize(
    ("case", "edit", "message"),
    [
        ("typo", lambda cams: cams[3].update(T_world_camera=cams[3].pop("T_world_cam")),
         r"cameras\[3\] \(\w+\)\.T_world_camera: unknown key; did you mean 'T_world_cam'\?"),
        ("string_width", lambda cams: cams[3].update(width=str(cams[3]["width"])),
         r"cameras\[3\] \(\w+\)\.width: must be a positive integer, got '\d+'"),
        ("duplicate", lambda cams: cams[4].update(name=cams[3]["name"]), r"cameras\[4\]\.name: '\w+' names an earlier"),
        ("no_head_pose", lambda cams: cams[0].update(head_pose=None), r"cameras\[0\] \(\w+\)\.head_pose: missing"),
        ("static_head_pose", lambda cams: next(c for c in cams if c["role"] == "static_rgbd").update(head_pose=2),
         r"\.head_pose: a static_rgbd camera has none"),
        ("flat_K", lambda cams: cams[2].update(K=sum(cams[2]["K"], [])), r"cameras\[2\] \(\w+\)\.K: must be a 3x3"),
        ("null_K", lambda cams: cams[2].update(K=None), r"cameras\[2\] \(\w+\)\.K: is null"),
        ("bool_head_pose", lambda cams: cams[0].update(head_pose=True), r"\.head_pose: must be an integer >= 0"),
    ],
)  # fmt: skip
def test_a_cameras_json_mistake_names_the_camera_the_key_and_the_problem(sim_dataset, tmp_path, case, edit, message):
    broken = _with_camera_edit(sim_dataset / "scene_0001", tmp_path / case, edit)
    with pytest.raises(DataError, match=message):
        Scene.load(broken)


def test_depth_and_colour_images_of_the_wrong_kind_are_refused_at_load(sim_dataset, tmp_path):
    broken = shutil.copytree(sim_dataset / "scene_0001", tmp_path / "eight_bit_depth")
    depth = broken / "depth" / "static_2.png"
    cv2.imwrite(str(depth), (cv2.imread(str(depth), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))
    with pytest.raises(DataError, match="static_2.png: depth must be a single-channel 16-bit PNG"):
        Scene.load(broken)
    broken = shutil.copytree(sim_dataset / "scene_0001", tmp_path / "grey")
    rgb = broken / "rgb" / "eye_left_04.png"
    cv2.imwrite(str(rgb), cv2.cvtColor(cv2.imread(str(rgb)), cv2.COLOR_BGR2GRAY))
    with pytest.raises(DataError, match="eye_left_04.png: must be a colour image"):
        Scene.load(broken)
    broken = shutil.copytree(sim_dataset / "scene_0001", tmp_path / "grey_alpha")  # OpenCV reads it as 4 channels
    rgb = broken / "empty" / "eye_left_04.png"
    Image.fromarray(cv2.imread(str(rgb))[..., 0]).convert("LA").save(rgb)
    with pytest.raises(DataError, match="empty/eye_left_04.png: must be a colour image"):
        Scene.load(broken)


def test_scene_images_are_read_as_stored_whatever_their_exif_orientation(sim_dataset, tmp_path):
    """As the service decodes a request's PNG: training and evaluation see the pixels K describes."""
    scene = Scene.load(sim_dataset / "scene_0001")
    tagged = shutil.copytree(sim_dataset / "scene_0001", tmp_path / "tagged")
    exif = Image.Exif()
    exif[0x0112] = 3  # rotate 180 degrees to display
    Image.fromarray(scene.rgb("eye_left_04")).save(tagged / "rgb" / "eye_left_04.png", exif=exif.tobytes())
    np.testing.assert_array_equal(Scene.load(tagged).rgb("eye_left_04"), scene.rgb("eye_left_04"))


def test_a_rig_without_a_right_eye_names_the_setting_it_cannot_give(sim_dataset, tmp_path):
    """A recorded rig with one eye: stereo_mid is unavailable (a DataError naming the camera it lacks), the other
    settings are not; training draws those steps' sources as its other steps do (tests/test_training.py)."""
    one_eye = _with_camera_edit(
        sim_dataset / "scene_0001", tmp_path / "one_eye", lambda cams: cams.__setitem__(
            slice(None), [c for c in cams if c["role"] != "eye_right"])
    )  # fmt: skip
    scene = Scene.load(one_eye)
    with pytest.raises(SettingUnavailable, match=r"has no eye_right camera at head pose \d+, which stereo_mid reads"):
        setting_cameras(scene, "stereo_mid")
    assert len(setting_cameras(scene, "left_lmr")) == 3 and setting_cameras(scene, "static_only")
    grid = scene.grid.sub_grid(voxel_size=0.01)
    with pytest.raises(SettingUnavailable, match="which the SGBM baseline reads; --no-baselines"):
        StereoSGBMPredictor().predict(scene, setting_cameras(scene, "left_lmr"), grid)


ORACLE_MAE_MM = 8.0  # measured 5.5 mm over 10 scenes of data/sim (median 3.9 mm; 96% of object pixels hit)


def test_gt_oracle_depth_matches_sensor(scenes):
    """Depth rendered from the GT label grid (nearest voxel, 5 mm steps, D rule) vs rendered sensor depth
    on object pixels of the RGB-D targets."""
    errs = []
    for scene in scenes:
        labels, grid = scene.gt_labels()
        for name in RGBD_TARGETS:
            cam = scene.camera(name)
            d_gt = render_depth_from_labels(labels, grid, cam, step=0.005)
            d, seg = scene.depth(name), scene.seg(name)
            m = (seg > 0) & np.isfinite(d) & np.isfinite(d_gt)
            assert m.sum() > 0.9 * ((seg > 0) & np.isfinite(d)).sum(), (scene.root, name)  # rims: 1 cm voxels
            errs.append(np.abs(d_gt[m] - d[m]))
    mae_mm = 1000 * float(np.mean(np.concatenate(errs)))
    print(f"GT oracle depth MAE on object pixels: {mae_mm:.2f} mm")
    assert mae_mm < ORACLE_MAE_MM


def test_mug_interior_stays_free():
    from occupancy.sim import objects as so
    from occupancy.sim.rig import load_rig, workspace_grid

    grid = workspace_grid(load_rig())
    spec = so.ObjectSpec("mug", "mesh", {"extent": 0.12}, (1, 0, 0), (0, 1, 0), None, 0, 0.12, "objects/mug.obj")
    md = so.object_mesh(spec)
    # the normalised mug's opening faces +z; stand it on the table with its cup centred on a voxel column
    lo = md.vertices.min(0) * spec.scale
    cup_xy = np.array([0.0, lo[1] + 0.041])  # the mug body (radius 4.1 cm) sits at the -y end, handle at +y
    pos = np.array([0.005, 0.005, 0.0]) - np.array([*cup_xy, lo[2]])
    occ = so.voxelize_object(spec, pos, [0, 0, 0, 1], grid)
    centres = grid.centers().reshape(*grid.shape, 3)
    r = np.hypot(centres[..., 0] - 0.005, centres[..., 1] - 0.005)
    z = centres[..., 2]
    assert not occ[(r < 0.025) & (z > 0.02) & (z < 0.1)].any()  # the inside of the cup is empty
    assert occ[(r < 0.025) & (z < 0.01)].all()  # its bottom is solid
    wall = (r > 0.034) & (r < 0.04) & (z > 0.02) & (z < 0.09)
    assert occ[wall].mean() > 0.5


@pytest.mark.parametrize("mesh_file", ["objects/mug.obj", "lego/lego.obj", "random_urdfs/123/123.obj"])
def test_mesh_voxelisation_gives_trimeshs_voxels(mesh_file, tmp_path, monkeypatch):
    """The compiled subdivision marks the voxels trimesh's voxelize_subdivide marks, and the filled occupancy is
    trimesh's voxelized().fill() (at a coarser pitch than the simulator's, for time)."""
    pytest.importorskip("pybullet")
    import trimesh

    from occupancy.sim import objects as so
    from occupancy.sim.surface_voxels import surface_voxels

    per_extent = 32
    md = so.mesh_asset(mesh_file)
    mesh = trimesh.Trimesh(md.vertices, md.faces, process=True)
    expected = mesh.voxelized(1.0 / per_extent)
    surface, origin_index = surface_voxels(mesh.vertices, mesh.faces, 1.0 / per_extent)
    np.testing.assert_array_equal(surface, expected.matrix)
    np.testing.assert_array_equal(origin_index / per_extent, expected.transform[:3, 3])
    monkeypatch.setenv(so.FINE_OCCUPANCY_CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(so, "MESH_VOXELS_PER_EXTENT", per_extent)
    so.mesh_fine_occupancy.cache_clear()
    try:
        matrix, origin, pitch = so.mesh_fine_occupancy(mesh_file)
    finally:
        so.mesh_fine_occupancy.cache_clear()
    filled = expected.fill()
    assert pitch == 1.0 / per_extent and matrix.sum() > surface.sum()
    np.testing.assert_array_equal(matrix, filled.matrix)
    np.testing.assert_array_equal(origin, filled.transform[:3, 3])


def test_mesh_voxelisation_refuses_a_mesh_its_rounds_cannot_refine():
    trimesh = pytest.importorskip("trimesh")

    from occupancy.sim.surface_voxels import surface_voxels

    triangle = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="max_iter"):
        trimesh.Trimesh(*triangle).voxelized(0.01, max_iter=3)
    with pytest.raises(ValueError, match="max_iter"):
        surface_voxels(*triangle, 0.01, max_iter=3)
    for bad in ((np.array([[0.0, 0.0, np.nan]] * 3), triangle[1]), (triangle[0], np.array([[0, 1, 3]]))):
        with pytest.raises(ValueError):  # the compiled loop would read or write out of bounds
            surface_voxels(*bad, 0.25)
    with pytest.raises(ValueError, match="pitch"):
        surface_voxels(*triangle, 0.0)
    surface, _ = surface_voxels(*triangle, 0.25, max_iter=4)  # the long edge needs 4 rounds to reach 0.125
    np.testing.assert_array_equal(surface, trimesh.Trimesh(*triangle).voxelized(0.25, max_iter=4).matrix)


def test_mesh_voxelisation_is_cached_on_disk(tmp_path, monkeypatch):
    pytest.importorskip("pybullet")
    from occupancy.sim import objects as so

    monkeypatch.setenv(so.FINE_OCCUPANCY_CACHE_ENV, str(tmp_path))
    so.mesh_fine_occupancy.cache_clear()
    computed = so.mesh_fine_occupancy("domino/domino.obj")
    (cached,) = tmp_path.glob("*.npz")
    so.mesh_fine_occupancy.cache_clear()
    read = so.mesh_fine_occupancy("domino/domino.obj")
    assert read[0].dtype == bool and read[0].any()
    for a, b in zip(computed, read, strict=True):
        np.testing.assert_array_equal(a, b)
    cached.write_bytes(b"not a zip")  # a damaged file is computed again and replaced
    so.mesh_fine_occupancy.cache_clear()
    np.testing.assert_array_equal(so.mesh_fine_occupancy("domino/domino.obj")[0], computed[0])
    with np.load(cached) as z:
        assert tuple(z["shape"]) == computed[0].shape
    assert not list(tmp_path.glob("*.part"))
    monkeypatch.setenv(so.FINE_OCCUPANCY_CACHE_ENV, str(tmp_path / "a_file"))
    (tmp_path / "a_file").write_text("")  # an unusable cache folder only costs the computation
    so.mesh_fine_occupancy.cache_clear()
    np.testing.assert_array_equal(so.mesh_fine_occupancy("domino/domino.obj")[0], computed[0])
    so.mesh_fine_occupancy.cache_clear()


def test_contact_sheet_shows_the_cameras_a_rig_has():
    """Any rig's scene previews: static cameras of any names and count, an even number of head poses, no right
    eye; 4 tiles a row, the last padded."""
    from occupancy.sim.preview import TILE, contact_sheet, sheet_cameras

    cameras = [{"name": f"eye_left_{p:02d}", "role": "eye_left", "head_pose": p} for p in range(4)]
    cameras += [{"name": f"head_rgbd_{p:02d}", "role": "head_rgbd", "head_pose": p} for p in range(4)]
    cameras += [{"name": n, "role": "static_rgbd", "head_pose": None} for n in ("static_left", "static_right")]
    views = {c["name"]: (np.full((40, 64, 3), 128, np.uint8), np.full((40, 64), 0.8)) for c in cameras}
    labels = np.zeros((8, 8, 4), np.uint8)
    assert sheet_cameras(cameras) == (
        ["eye_left_00", "eye_left_02", "eye_left_03"],
        ["head_rgbd_02", "static_left", "static_right"],
    )
    sheet = contact_sheet(views, labels, {"cameras": cameras})
    # eye_left at poses 0, 2, 3; head_rgbd at 2 and both static cameras, each with its depth; the top-down labels
    tiles = 3 + 2 * 3 + 1
    assert sheet.shape == (TILE[1] * -(-tiles // 4), TILE[0] * 4, 3) and sheet.dtype == np.uint8
    assert sheet[-TILE[1] :, -TILE[0] :].max() == 0  # the padding tile
    only_static = [c for c in cameras if c["role"] == "static_rgbd"]
    assert contact_sheet(views, labels, {"cameras": only_static}).shape == (TILE[1] * 2, TILE[0] * 4, 3)

"""ONNX export parity, the checked model loader, the engine's fast paths against its reference path, bad input."""

import hashlib
import json
import re
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from occupancy.camera import Camera
from occupancy.data import Scene
from occupancy.engine import (
    DEPTH_FILL_TOLERANCE_SPACINGS,
    DEPTH_MIN_EXACT_ALPHA,
    EngineError,
    OccupancyEngine,
    SourceView,
    camera_from_request,
    decode_image,
    scene_nbytes,
)
from occupancy.limits import EngineLimits
from occupancy.model import load_checkpoint
from occupancy.model.network import prepare_views
from occupancy.model_files import DEFAULT_MODEL_DIR, ModelFileError, load_manifest
from occupancy.precision import resolve_precision
from occupancy.render import image_lattice, render_rays, sample_rays
from occupancy_cli.main import main as occupancy_main
from occupancy_client.protocol import STATE_UNKNOWN, look_at
from occupancy_export.onnx_export import CONVOLUTIONS, last_convolutions

SOURCE_POSES = (0, 7, 14, 3, 10)


@pytest.fixture(scope="module")
def shipped():
    """The shipped default model: torch checkpoint + its ONNX export."""
    net, _ = load_checkpoint(DEFAULT_MODEL_DIR / "model.pt")
    return net, OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32", onnx_precision="fp32")


@pytest.fixture(scope="module")
def scene(sim_dataset):
    return Scene.load(sim_dataset / "scene_0002")


def _sources(scene, count):
    names = [scene.find("eye_left", p)[0] for p in SOURCE_POSES[:count]]
    return [SourceView(scene.rgb(n), scene.camera(n)) for n in names]


def _max_relative_diff(onnx_out: np.ndarray, torch_out: torch.Tensor) -> float:
    """max |onnx - torch| over the scale of the torch output (at least 1): float32 reorderings grow with it."""
    ref = torch_out.numpy()
    return float(np.abs(onnx_out - ref).max() / max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("views", [1, 3, 5])
def test_onnx_matches_torch(shipped, scene, views):
    """Each exported graph against its torch module on the same input, then the serving chains end to end: encoder,
    U-Net and renderer MLP against the checkpoint, and what the folder serves (its density head, where it has one)
    against the same modules in torch, on the views the engine builds the scene from (at most its scene_views)."""
    net, engine = shipped
    sources = _sources(scene, views)
    cfg = net.config
    sv = prepare_views([s.camera for s in sources], [s.image_rgb for s in sources], cfg.image_width, cfg.image_height)
    teacher = OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32", onnx_precision="fp32", density_head=False)
    normalised = net.normalize(sv.images)
    with torch.no_grad():
        feats_t = net.encoder(normalised)
        vol_t = net.unet(net.cost_volume(feats_t, sv.images, sv.projection, sv.image_size))
    assert _max_relative_diff(teacher.encoder.run(None, {"images": normalised.numpy()})[0], feats_t) <= 1e-4
    feeds = {
        "features": feats_t.numpy(),
        "images": sv.images.numpy(),
        "projection": sv.projection.numpy(),
        "image_size": sv.image_size.numpy(),
    }
    vol_o = teacher.onnx_session_of(teacher.model_dir / "volume.onnx").run(None, feeds)[0]
    assert np.abs(vol_o - vol_t.numpy()).max() <= 1e-4
    # what the engine serves: the compiled cost volume, then the graph's U-Net
    assert np.abs(teacher.neural_volume(**feeds) - vol_t.numpy()).max() <= 1e-4
    rng = np.random.default_rng(views)
    lo, hi = np.asarray(engine.workspace.bounds_min), np.asarray(engine.workspace.bounds_max)
    pts = torch.from_numpy(rng.uniform(lo, hi, (10_000, 3))).float()
    used = [sources[i] for i in engine.encode(sources).source_indices]
    assert len(used) == min(views, engine.scene_views)
    sv = prepare_views([s.camera for s in used], [s.image_rgb for s in used], cfg.image_width, cfg.image_height)
    with torch.no_grad():
        vol_t = net.encode_volume(sv)
        alpha_t = net.alpha(vol_t, pts, sv)  # the checkpoint's own MLP
    assert np.abs(teacher.alpha_at(teacher.encode(sources), pts).numpy() - alpha_t.numpy()).max() <= 1e-3

    with torch.no_grad():
        pos = net.field.normalized_position(pts)
        served_sigma_t = engine.field.density_mlp.density(net.field.point_features(vol_t, pos, pts, sv), pos)
    served_alpha_t = 1.0 - torch.exp(-served_sigma_t)
    assert np.abs(engine.alpha_at(engine.encode(sources), pts).numpy() - served_alpha_t.numpy()).max() <= 1e-3


def test_shipped_encoder_graph_normalises_with_layernorm(shipped):
    """The shipped encoder.onnx writes its GroupNorms as LayerNormalization (the faster formulation), and the module
    that export substitutes computes GroupNorm's function on the torch side too."""
    from occupancy_export.onnx_export import GroupNormAsLayerNorm

    ops = {node.op_type for node in onnx.load(str(DEFAULT_MODEL_DIR / "encoder.onnx")).graph.node}
    assert "LayerNormalization" in ops and "InstanceNormalization" not in ops and "Mul" not in ops
    torch.manual_seed(0)
    norm = torch.nn.GroupNorm(4, 16)
    torch.nn.init.normal_(norm.weight)
    torch.nn.init.normal_(norm.bias)
    x = 3 * torch.randn(2, 16, 9, 7) + 1
    with torch.no_grad():
        assert torch.allclose(GroupNormAsLayerNorm(norm)(x), norm(x), atol=1e-5)


@pytest.mark.parametrize("onnx_precision", ["fp32", "int8"])
def test_the_engine_serves_volume_onnx_cut_at_its_cost_volume(shipped, scene, onnx_precision):
    """The engine runs the compiled cost volume, then volume.onnx's U-Net alone (or its int8 copy's): the graph's
    answer on the same inputs (to the bit on the AMD EPYC the figures come from; held here within float rounding
    of the cost volume's sums); a graph without the cost volume (here the encoder's) is refused, naming the file."""
    from occupancy.engine import unet_graph
    from occupancy.model.cost_volume import cost_volume_channels

    net, _ = shipped
    engine = OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32", onnx_precision=onnx_precision)
    cost_shape = (1, cost_volume_channels(net.config.feature_channels), *net.grid.shape)
    assert [tuple(i.shape) for i in engine.unet.get_inputs()] == [cost_shape]
    unet = onnx.load_from_string(unet_graph(DEFAULT_MODEL_DIR / engine.onnx_files["volume.onnx"], cost_shape))
    ops = {node.op_type for node in unet.graph.node}
    assert "GridSample" not in ops and "ReduceSum" not in ops and "Conv" in ops
    sources = _sources(scene, 3)
    sv = prepare_views(
        [s.camera for s in sources], [s.image_rgb for s in sources], engine.image_width, engine.image_height
    )
    feeds = {
        "features": engine.encoder.run(None, {"images": (sv.images.numpy() - engine.mean) / engine.std})[0],
        "images": sv.images.numpy(),
        "projection": sv.projection.numpy(),
        "image_size": sv.image_size.numpy(),
    }
    whole = engine.onnx_session_of(engine.model_dir / engine.onnx_files["volume.onnx"]).run(None, feeds)[0]
    served = engine.neural_volume(**feeds)
    # fp32: float rounding only; int8: a cost-volume value on a quantisation step's edge may round the other way
    assert np.abs(served - whole).max() <= (1e-5 if onnx_precision == "fp32" else 0.1) * np.abs(whole).max()
    assert np.abs(served - whole).mean() <= 1e-6 * np.abs(whole).max()
    with pytest.raises(ModelFileError, match="encoder.onnx: no cost volume of shape"):
        unet_graph(DEFAULT_MODEL_DIR / "encoder.onnx", cost_shape)


def test_a_volume_graph_whose_unet_reads_more_than_the_cost_volume_is_refused(tmp_path):
    from onnx import TensorProto, helper

    from occupancy.engine import unet_graph

    shape = (1, 2, 1, 1, 1)
    graph = helper.make_graph(
        [
            helper.make_node("Reshape", ["flat", "shape"], ["cost"]),
            helper.make_node("Add", ["cost", "other"], ["volume"]),
        ],
        "volume",
        [
            helper.make_tensor_value_info("flat", TensorProto.FLOAT, [2]),
            helper.make_tensor_value_info("other", TensorProto.FLOAT, list(shape)),
        ],
        [helper.make_tensor_value_info("volume", TensorProto.FLOAT, list(shape))],
        [helper.make_tensor("shape", TensorProto.INT64, [5], list(shape))],
    )
    path = tmp_path / "volume.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]), str(path))
    with pytest.raises(ModelFileError, match="is not a U-Net alone"):
        unet_graph(path, shape)


def test_manifest_describes_the_files(shipped):
    manifest = load_manifest(DEFAULT_MODEL_DIR)
    assert manifest["opset"] == 20
    assert set(manifest["files"]) >= {"encoder.onnx", "volume.onnx", "renderer.pt"}
    assert manifest["sample_spacing"] > 0 and manifest["workspace"]["bounds_min"]
    for f in ("encoder.onnx", "volume.onnx"):
        dims = ort.InferenceSession(str(DEFAULT_MODEL_DIR / f)).get_inputs()[0].shape
        assert isinstance(dims[0], str), f"{f}: the view count must be a dynamic axis, got {dims}"
    total = sum((DEFAULT_MODEL_DIR / f).stat().st_size for f in manifest["files"])
    assert total <= 20 * 2**20


@pytest.mark.parametrize("victim", ["encoder.onnx", "volume.onnx", "renderer.pt"])
def test_loader_refuses_corrupted_files(tmp_path, victim):
    model = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, model)
    data = bytearray((model / victim).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (model / victim).write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match=victim):
        OccupancyEngine(model)
    (model / victim).unlink()
    with pytest.raises(ModelFileError, match=f"{victim}: missing"):
        load_manifest(model)


MANIFEST_DAMAGE = [
    (lambda m: [m], r"must hold a JSON object, got list"),
    (lambda m: m | {"files": [1]}, r"files: must be an object"),
    (lambda m: m | {"files": m["files"] | {"../manifest.json": m["files"]["renderer.pt"]}}, r"not the name of a file"),
    (lambda m: m | {"files": m["files"] | {"encoder.onnx": "abc"}}, r"files.encoder.onnx: must be an object"),
    (lambda m: {k: v for k, v in m.items() if k != "model_config"}, r"model_config: missing"),
    (lambda m: m | {"sample_spacing": -0.01}, r"sample_spacing: must be a positive number"),
    (lambda m: m | {"image": "big"}, r"image: must hold a width and a height"),
    (lambda m: m | {"workspace": {"bounds_min": [0, 0, 0], "bounds_max": [-1, 1, 1]}}, r"workspace: must hold"),
    (lambda m: m | {"max_views": 0}, r"max_views: must be a positive integer"),
]


@pytest.mark.parametrize(("damage", "problem"), MANIFEST_DAMAGE)
def test_a_manifest_of_the_wrong_shape_is_refused_naming_it_and_the_key(tmp_path, damage, problem):
    model = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, model)
    manifest = json.loads((model / "manifest.json").read_text())
    (model / "manifest.json").write_text(json.dumps(damage(manifest)))
    with pytest.raises(ModelFileError, match=problem) as e:
        load_manifest(model)
    assert e.value.path.endswith("manifest.json")


def test_a_model_folder_given_by_a_relative_path_loads(monkeypatch):
    """`occupancy bench --model occupancy/models/default` from the repository root: every file is read once
    from the folder, not from the folder joined to itself."""
    monkeypatch.chdir(DEFAULT_MODEL_DIR.parent)
    engine = OccupancyEngine(DEFAULT_MODEL_DIR.name, onnx_precision="int8")
    assert engine.served_graphs.startswith("encoder.onnx")


@pytest.mark.parametrize("victim", ["encoder.onnx", "volume.int8.onnx", "renderer.pt"])
def test_a_file_that_matches_its_checksum_but_does_not_load_is_refused_naming_it(tmp_path, victim):
    """Checksums catch a damaged copy; a folder written wrong (its files truncated, then hashed) fails to load."""
    model = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, model)
    data = (model / victim).read_bytes()
    (model / victim).write_bytes(data[: len(data) // 2])
    manifest = json.loads((model / "manifest.json").read_text())
    manifest["files"][victim] = {"sha256": hashlib.sha256(data[: len(data) // 2]).hexdigest()}
    (model / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match=f"{victim}: does not load"):
        OccupancyEngine(model)


def test_a_file_that_is_not_a_model_file_is_refused_naming_it(tmp_path):
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    with pytest.raises(ModelFileError, match=r"notes.txt: is not a model file"):
        load_checkpoint(tmp_path / "notes.txt")
    with pytest.raises(ModelFileError, match=r"missing.pt: no such model file"):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_fast_paths_agree_with_the_reference(shipped, scene, precision):
    engine = OccupancyEngine(DEFAULT_MODEL_DIR, precision=precision)
    encoded = engine.encode(_sources(scene, 3))
    fast = engine.voxels(encoded, voxel_size=0.01, encodings=("state_u8",))
    ref = engine.voxels(encoded, voxel_size=0.01, encodings=("state_u8",), reference=True)
    occ_f, occ_r = fast.state == 1, ref.state == 1
    union = np.logical_or(occ_f, occ_r).sum()
    assert union > 0
    assert np.logical_and(occ_f, occ_r).sum() / union >= 0.98
    cam = scene.camera(scene.find("head_rgbd", 7)[0])
    d_fast = engine.depth(encoded, cam).depth_m
    d_ref = engine.depth(encoded, cam, reference=True).depth_m
    both = np.isfinite(d_fast) & np.isfinite(d_ref)
    assert both.sum() > 100
    assert np.abs(d_fast[both] - d_ref[both]).mean() <= 0.002


def test_depth_map_marches_its_lattice_and_fills_the_pixels_between_within_the_tolerance(shipped, scene):
    _, engine = shipped
    encoded = engine.encode(_sources(scene, 3))
    cam = scene.camera(scene.find("head_rgbd", 7)[0])
    depth = engine.depth(encoded, cam).depth_m
    marcher, exact = engine.depth_field(encoded)
    origins, dirs, z_scale = cam.rays()
    t_hit, _, _ = marcher.march(origins, dirs, exact, DEPTH_MIN_EXACT_ALPHA)
    every_pixel = (t_hit.numpy() * z_scale).reshape(cam.height, cam.width).astype(np.float32)
    assert engine.depth_lattice(cam) and engine.lattice_spacing(cam) <= 0.01
    lattice = image_lattice(cam.height, cam.width)
    same = (depth == every_pixel) | (np.isnan(depth) & np.isnan(every_pixel))
    assert same[lattice].mean() >= 0.999  # the same rays (MLP batches of other sizes may round otherwise)
    hit = np.isfinite(depth)
    assert (hit == np.isfinite(every_pixel)).mean() >= 0.999
    diff = np.abs(depth - every_pixel)[hit & np.isfinite(every_pixel)]
    assert (diff > 0).sum() > 100  # interpolated pixels
    assert diff.mean() <= 0.001
    assert diff.max() <= 2 * DEPTH_FILL_TOLERANCE_SPACINGS * engine.sample_spacing


def test_depth_maps_of_several_cameras_march_together_and_answer_as_each_alone(shipped, scene, monkeypatch):
    """`depth_maps` marches the rays of all its cameras in one march per pass (the lattice's, then the undecided
    pixels'), a camera too coarse for the lattice at every pixel in the first, or in calls of at most
    MARCH_CHUNK_RAYS rays; each map and colour image is the one `depth` gives that camera alone (up to MLP batches of
    other sizes rounding otherwise)."""
    from occupancy import render

    _, engine = shipped
    encoded = engine.encode(_sources(scene, 3))
    head, other_pose = (scene.camera(scene.find("head_rgbd", pose)[0]) for pose in (7, 3))
    static = scene.camera(sorted(n for n in scene.cameras if scene.cameras[n].role == "static_rgbd")[0])
    coarse = head.resized(head.width // 4, head.height // 4)
    cameras, rgb = [head, coarse, other_pose, static], [False, True, False, False]
    assert [engine.depth_lattice(c) for c in cameras] == [True, False, True, False]
    alone = [engine.depth(encoded, c, rgb=r) for c, r in zip(cameras, rgb, strict=True)]
    marches = []
    march = render.AlphaGridMarch.march
    monkeypatch.setattr(render.AlphaGridMarch, "march", lambda self, *a, **k: marches.append(1) or march(self, *a, **k))
    together = engine.depth_maps(encoded, cameras, rgb)
    assert len(marches) == 2
    # in calls of at most MARCH_CHUNK_RAYS rays: more marches, each within the bound, the same maps
    sizes = []
    monkeypatch.setattr(render, "MARCH_CHUNK_RAYS", 4096)
    monkeypatch.setattr(
        render.AlphaGridMarch, "march", lambda self, o, *a, **k: sizes.append(len(o)) or march(self, o, *a, **k)
    )
    chunked = engine.depth_maps(encoded, cameras, rgb)
    assert len(sizes) > 2 and max(sizes) <= 4096
    for a, t, c in zip(alone, together, chunked, strict=True):
        assert a.depth_m.shape == t.depth_m.shape and np.isfinite(t.depth_m).sum() > 100
        for other in (t, c):
            same = (a.depth_m == other.depth_m) | (np.isnan(a.depth_m) & np.isnan(other.depth_m))
            assert same.mean() >= 0.999
            assert (a.rgb is None) == (other.rgb is None)
            if a.rgb is not None:
                assert np.abs(a.rgb.astype(int) - other.rgb.astype(int)).max() <= 1


def test_colour_renders_only_the_samples_that_can_show_and_matches_every_sample_rendered(shipped, scene):
    """`rgb: true` against the colour of every ray sample through the full MLP (`render_rays`, the eval's): the
    samples the depth march takes as empty and those of weight below RGB_MIN_WEIGHT left out change a pixel by a
    few 8-bit levels at most."""
    _, engine = shipped
    encoded = engine.encode(_sources(scene, 3))
    cam = scene.camera(scene.find("head_rgbd", 7)[0]).resized(64, 48)
    fast = engine.depth(encoded, cam, rgb=True).rgb.reshape(-1, 3).astype(int)
    origins, dirs, _ = cam.rays()
    samples = sample_rays(origins, dirs, engine.workspace, engine.sample_spacing)
    with torch.inference_mode():
        every = render_rays(engine.field, encoded.volume, samples, dirs, torch.zeros(len(origins), 3), encoded.views)
    every = (every["rgb"].clamp(0, 1) * 255).round().numpy().astype(int)
    assert every.max() > 100  # the objects and the table are seen
    diff = np.abs(fast - every)
    assert diff.mean() <= 0.2 and diff.max() <= 8 and (diff.max(1) > 1).mean() <= 0.02


def test_a_depth_camera_whose_pixels_span_more_than_a_voxel_marches_every_pixel(shipped, scene):
    _, engine = shipped
    encoded = engine.encode(_sources(scene, 3))
    cam = scene.camera(scene.find("head_rgbd", 7)[0])
    coarse = cam.resized(cam.width // 4, cam.height // 4)
    assert not engine.depth_lattice(coarse) and engine.lattice_spacing(coarse) > 0.01
    marcher, exact = engine.depth_field(encoded)
    origins, dirs, z_scale = coarse.rays()
    t_hit, _, _ = marcher.march(origins, dirs, exact, DEPTH_MIN_EXACT_ALPHA)
    every_pixel = (t_hit.numpy() * z_scale).reshape(coarse.height, coarse.width).astype(np.float32)
    assert np.isfinite(every_pixel).sum() > 20
    np.testing.assert_array_equal(engine.depth(encoded, coarse).depth_m, every_pixel)
    behind = look_at((0.0, 0.0, 2.0), (0.0, 0.0, 3.0), (0.0, 1.0, 0.0))  # the workspace box lies behind it
    assert engine.lattice_spacing(Camera(cam.K, cam.width, cam.height, behind)) == float("inf")


def test_lattice_spacing_is_two_pixels_at_the_farthest_corner_and_grows_with_barrel_distortion(shipped, scene):
    _, engine = shipped
    cam = scene.camera(scene.find("head_rgbd", 7)[0])
    lo, hi = engine.workspace.bounds_min, engine.workspace.bounds_max
    corners = np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), axis=-1).reshape(-1, 3)
    z_far = (np.c_[corners, np.ones(8)] @ np.linalg.inv(cam.T_world_cam)[2]).max()
    assert cam.distortion is None and cam.K[0, 1] == 0.0
    np.testing.assert_allclose(engine.lattice_spacing(cam), 2.0 * z_far / min(cam.K[0, 0], cam.K[1, 1]), rtol=1e-6)
    barrel = Camera(cam.K, cam.width, cam.height, cam.T_world_cam, np.array([-0.1, 0.0, 0.0, 0.0, 0.0]))
    assert engine.lattice_spacing(barrel) > 1.1 * engine.lattice_spacing(cam)  # the corners' pixels spread
    assert engine.lattice_spacing(cam.resized(2, 2)) == 0.0  # every pixel on the lattice


@pytest.mark.skipif(resolve_precision("auto", torch.device("cpu")) != "bf16", reason="the CPU has no native bf16")
def test_the_reference_path_runs_the_mlp_in_fp32_whatever_the_fast_path_runs(shipped, scene):
    _, fp32 = shipped
    bf16 = OccupancyEngine(DEFAULT_MODEL_DIR, precision="bf16", onnx_precision="fp32")
    box = {"bounds_min": (-0.1, -0.1, 0.0), "bounds_max": (0.1, 0.1, 0.1), "encodings": ("alpha_f16",)}
    sources = _sources(scene, 2)
    alphas = {}
    for name, engine in (("fp32", fp32), ("bf16", bf16)):
        encoded = engine.encode(sources)
        alphas[name, "reference"] = engine.voxels(encoded, reference=True, **box).alpha
        alphas[name, "fast"] = engine.voxels(encoded, **box).alpha
    np.testing.assert_array_equal(alphas["bf16", "reference"], alphas["fp32", "reference"])
    assert not np.array_equal(alphas["bf16", "fast"], alphas["fp32", "fast"])  # the fast paths differ in precision
    with pytest.raises(EngineError, match="reference_precision"):
        OccupancyEngine(DEFAULT_MODEL_DIR, reference_precision="fp16")


def test_requests_count_their_mlp_points_and_the_fast_path_runs_fewer(shipped, scene):
    _, engine = shipped
    cam = scene.camera(scene.find("head_rgbd", 7)[0])
    counts = []
    for reference in (False, True):
        encoded = engine.encode(_sources(scene, 3))
        assert encoded.mlp_points == 0
        grid = engine.voxels(encoded, voxel_size=0.01, encodings=("state_u8",), reference=reference).grid
        if reference:
            assert encoded.mlp_points == grid.num_voxels  # the MLP at every voxel centre
        engine.depth(encoded, cam, reference=reference)
        counts.append(encoded.mlp_points)
    assert 0 < 10 * counts[0] < counts[1]


def test_outputs_have_the_requested_shapes(shipped, scene):
    _, engine = shipped
    encoded = engine.encode(_sources(scene, 2))
    sub = engine.voxels(
        encoded,
        bounds_min=(-0.1, -0.1, 0.0),
        bounds_max=(0.1, 0.2, 0.1),
        voxel_size=0.02,
        encodings=("alpha_f16", "state_u8", "visibility_u8", "occupied_points"),
    )
    assert sub.grid.shape == (10, 15, 5)
    assert sub.alpha.shape == sub.state.shape == sub.visibility.shape == (10, 15, 5)
    assert sub.alpha.dtype == np.float16 and sub.state.dtype == np.uint8
    assert set(np.unique(sub.state)) <= {0, 1, 255}
    assert sub.visibility.max() <= 2
    assert sub.occupied_points.shape == ((sub.state == 1).sum(), 3)
    alpha, inside = engine.query(encoded, np.array([[0.0, 0.0, 0.05], [5.0, 0.0, 0.0]]))
    assert inside.tolist() == [True, False] and alpha[1] == 0.0
    ply = engine.mesh_ply(encoded)
    assert ply.startswith(b"ply")


def _bad(engine, encoded, scene, what):
    good = _sources(scene, 1)[0]
    cam = good.camera
    if what == "no views":
        engine.encode([])
    elif what == "nine views":
        engine.encode([good] * 9)
    elif what == "empty image":
        decode_image(b"", "views[0].image")
    elif what == "corrupt image":
        decode_image(b"\x89PNG\r\n\x1a\nnot really", "views[0].image")
    elif what == "wrong image size":
        engine.encode([SourceView(good.image_rgb[:100], cam)])
    elif what == "non-finite pose":
        T = cam.T_world_cam.copy()
        T[0, 3] = np.nan
        camera_from_request(cam.K, cam.width, cam.height, T_world_cam=T, loc=("views", 0))
    elif what == "non-rigid pose":
        T = cam.T_world_cam.copy()
        T[:3, :3] *= 1.1
        camera_from_request(cam.K, cam.width, cam.height, T_world_cam=T, loc=("views", 0))
    elif what == "both poses":
        camera_from_request(cam.K, cam.width, cam.height, cam.T_world_cam, cam.T_cam_world, loc=("views", 0))
    elif what == "zero focal length":
        K = cam.K.copy()
        K[0, 0] = 0
        camera_from_request(K, cam.width, cam.height, T_world_cam=cam.T_world_cam, loc=("views", 0))
    elif what == "sub-box outside":
        engine.voxels(encoded, bounds_min=(-1.0, 0.0, 0.0), bounds_max=(0.0, 0.1, 0.1))
    elif what == "inverted sub-box":
        engine.voxels(encoded, bounds_min=(0.1, 0.0, 0.0), bounds_max=(0.0, 0.1, 0.1))
    elif what == "too many voxels":
        engine.voxels(encoded, voxel_size=0.002)
    elif what == "points not Nx3":
        engine.query(encoded, np.zeros((10, 2)))
    elif what == "unknown encoding":
        engine.voxels(encoded, encodings=("alpha_f64",))


# (case, the field the error names, what its problem says: a regex)
BAD = [
    ("no views", "views", r"must hold 1\.\.8 views, got 0"),
    ("nine views", "views", r"must hold 1\.\.8 views, got 9"),
    ("empty image", "views[0].image", r"empty"),
    ("corrupt image", "views[0].image", r"truncated or unreadable"),
    ("wrong image size", "views[0].image", r"is \d+x100 but the view declares width=\d+, height=\d+"),
    ("non-finite pose", "views[0].T_world_cam", r"non-finite"),
    ("non-rigid pose", "views[0].T_world_cam", r"not orthonormal"),
    ("both poses", "views[0].T_world_cam", r"exactly one of T_world_cam or T_cam_world, got both"),
    ("zero focal length", "views[0].K", r"focal lengths must be > 0, got fx=0\.0"),
    ("sub-box outside", "bounds_min", r"outside the workspace"),
    ("inverted sub-box", "bounds_max", r"must exceed bounds_min on every axis"),
    ("too many voxels", "voxel_size", r"over the limit of 200000"),
    ("points not Nx3", "points", r"N x 3 array, got shape \[10, 2\]"),
    ("unknown encoding", "encoding", r"unknown encoding 'alpha_f64'"),
]


@pytest.fixture(scope="module")
def limited_engine():
    return OccupancyEngine(DEFAULT_MODEL_DIR, limits=EngineLimits(max_voxels=200_000))


@pytest.mark.parametrize(("what", "field", "problem"), BAD, ids=[c[0] for c in BAD])
def test_engine_errors_name_the_field_and_the_problem(limited_engine, scene, what, field, problem):
    encoded = limited_engine.encode(_sources(scene, 1))
    with pytest.raises(EngineError) as err:
        _bad(limited_engine, encoded, scene, what)
    assert err.value.field == field
    assert re.search(problem, err.value.problem), err.value.problem


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    """(checkpoint, folder): a random tiny-config checkpoint and its `occupancy export` without int8."""
    from occupancy.config import ModelConfig, load_config
    from occupancy.model import build_model
    from occupancy.train import save_checkpoint

    root = tmp_path_factory.mktemp("tiny_export")
    cfg = load_config("tiny")
    torch.manual_seed(0)
    save_checkpoint(root / "model.pt", build_model(ModelConfig.from_config(cfg)), None, 0, cfg)
    out = root / "export"
    occupancy_main(["export", "--model", str(root / "model.pt"), "--out", str(out)])
    return root / "model.pt", out


def test_export_cli_writes_a_checksummed_model_whose_graphs_take_one_to_eight_views(tiny_export):
    from occupancy.config import load_config

    """`occupancy export` on a random tiny-config checkpoint: the manifest lists every file with its sha256, and the
    served graphs take a dynamic view count: for 1 and for 8 different views the engine's neural volume is the
    torch model's."""
    checkpoint, out = tiny_export
    net, _ = load_checkpoint(checkpoint)
    files = load_manifest(out)["files"]
    assert {"encoder.onnx", "volume.onnx", "renderer.pt"} <= set(files)
    for name, entry in files.items():
        assert entry["sha256"] == hashlib.sha256((out / name).read_bytes()).hexdigest(), name
    engine = OccupancyEngine(out, precision="fp32", onnx_precision="fp32")
    width, height = net.config.image_width, net.config.image_height
    K = np.array([[200.0, 0, width / 2], [0, 200.0, height / 2 - 1], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for count in (1, 8):
        sources = [
            SourceView(
                rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
                Camera(K, width, height, look_at(np.array([-0.6, -0.2 + 0.05 * i, 0.3]), np.array([0.0, 0.0, 0.05]))),
            )
            for i in range(count)
        ]
        sv = prepare_views([s.camera for s in sources], [s.image_rgb for s in sources], width, height)
        images = sv.images.numpy()
        features = engine.encoder.run(None, {"images": (images - engine.mean) / engine.std})[0]
        volume = engine.neural_volume(features, images, sv.projection.numpy(), sv.image_size.numpy())
        with torch.no_grad():
            volume_t = net.encode_volume(sv)
        assert volume.shape == volume_t.shape == (1, net.config.volume_channels, *net.grid.shape)
        assert np.abs(volume - volume_t.numpy()).max() <= 1e-4
    # `occupancy export` has a scene built from at most the views a training step gave (the tiny config's
    # max_source_views), the ones spread out the most
    trained = load_manifest(out)["scene_views"]
    assert trained == load_config("tiny").train.max_source_views < 8
    assert engine.encode(sources).views.images.shape[0] == trained


def test_export_scene_views_is_a_choice_in_one_to_max_views(tiny_export, tmp_path, capsys):
    """`occupancy export --scene-views N` writes N (a cap chosen on validation scenes) in place of the trained view
    count; outside 1..max_views it stops with the option and the range before it writes a file. It prints the
    version it wrote and where it came from."""
    from occupancy.config import load_config

    checkpoint, _ = tiny_export
    occupancy_main(["export", "--model", str(checkpoint), "--out", str(tmp_path / "two"), "--scene-views", "2"])
    version = load_config("tiny").version
    assert f"manifest.json (version {version}, the training config's: --version sets" in capsys.readouterr().out
    assert load_manifest(tmp_path / "two")["scene_views"] == 2
    assert OccupancyEngine(tmp_path / "two", precision="fp32", onnx_precision="fp32").scene_views == 2
    with pytest.raises(SystemExit, match=r"scene_views: must be in 1\.\.8 \(the model's max_views\), got 9"):
        occupancy_main(["export", "--model", str(checkpoint), "--out", str(tmp_path / "nine"), "--scene-views", "9"])
    assert not (tmp_path / "nine").exists()


@pytest.mark.parametrize("colour_options", [{}, {"point_colour_patch_px": 1.0, "point_colour_view_share": True}])
def test_engine_serves_a_model_that_reads_the_source_colours(tmp_path, scene, colour_options):
    """A `point_colours` model (tiny config, random weights; at the point's pixel, or at a 5-tap cross with the share
    of views that see the point) exported and served: the engine hands the field the source views and the model's
    colour options, so its alpha is the torch model's, and its outputs run."""
    from occupancy.config import ModelConfig, load_config
    from occupancy.model import build_model
    from occupancy.train import save_checkpoint

    cfg = load_config("tiny").updated({"model": {"point_colours": True, **colour_options}})
    torch.manual_seed(0)
    net = build_model(ModelConfig.from_config(cfg)).eval()
    save_checkpoint(tmp_path / "model.pt", net, None, 0, cfg)
    out = tmp_path / "export"
    occupancy_main(["export", "--model", str(tmp_path / "model.pt"), "--out", str(out)])  # the command's main()
    assert load_manifest(out)["model_config"]["point_colours"] is True
    engine = OccupancyEngine(out, precision="fp32", onnx_precision="fp32")
    sources = _sources(scene, 3)
    encoded = engine.encode(sources)
    sv = prepare_views([s.camera for s in sources], [s.image_rgb for s in sources], 192, 108)
    pts = torch.from_numpy(np.random.default_rng(0).uniform((-0.3, -0.4, 0), (0.3, 0.4, 0.3), (5000, 3))).float()
    with torch.no_grad():
        alpha_t = net.alpha(net.encode_volume(sv), pts, sv)
    assert np.abs(engine.alpha_at(encoded, pts).numpy() - alpha_t.numpy()).max() <= 1e-3
    cam = scene.camera(scene.find("head_rgbd", 7)[0]).resized(80, 60)
    assert engine.depth(encoded, cam, rgb=True).depth_m.shape == (60, 80)
    assert engine.voxels(encoded, encodings=("state_u8",), voxel_size=0.02).state.shape == (30, 40, 15)
    # the cost volume holds the colour columns at its voxels for one tap without the view share, not for these
    assert (encoded.voxel_colours is None) == bool(colour_options)
    assert scene_nbytes(encoded) == engine.scene_nbytes_estimate(3)


def test_alpha_at_the_volumes_voxels_reads_its_rows_from_the_volume_and_the_cost_volume(
    shipped, tiny_export, scene, monkeypatch
):
    """On the neural volume's own grid (the coarsest workspace level), the MLP's input rows come from the voxels
    and the cost volume's colour columns: the alpha of the lookups at the same centres to float rounding, for the
    shipped model (colours at one tap) in fp32 and bf16, and one that reads no colours."""
    from occupancy.model.renderer import FrozenField

    _, engine = shipped
    calls = []
    at_voxels = FrozenField.alpha_at_voxels
    monkeypatch.setattr(FrozenField, "alpha_at_voxels", lambda *a: calls.append(1) or at_voxels(*a))
    models = (
        engine,
        OccupancyEngine(DEFAULT_MODEL_DIR, precision="bf16", onnx_precision="fp32"),
        OccupancyEngine(tiny_export[1], precision="fp32", onnx_precision="fp32"),
    )
    for model in models:
        encoded = model.encode(_sources(scene, 3))
        assert encoded.voxel_colours is not None and encoded.voxel_colours.shape[1] == model.voxel_colour_width
        assert scene_nbytes(encoded) == model.scene_nbytes_estimate(3)
        grid = model.workspace.sub_grid(voxel_size=model.workspace.voxel_size)
        alpha, seen = model.seen_alpha(encoded, grid)
        looked_up = model.alpha_at(encoded, torch.from_numpy(grid.centers()).float()).view(grid.shape)
        assert (seen > 0).sum() > 1000 and (alpha[seen == 0] == 0).all()
        # inputs a float rounding apart: in bf16 an input can round to the next bf16 value
        assert (alpha - looked_up)[seen > 0].abs().max() <= (1e-3 if model.precision == "bf16" else 1e-5)
    assert len(calls) == len(models)  # each took the voxels' rows, not the lookups


@pytest.mark.parametrize("reference", [False, True])
def test_voxels_whose_centres_lie_beyond_the_workspace_are_unknown(shipped, scene, reference):
    """A voxel size that does not divide the box rounds the grid up: the last layer's centres lie past the
    workspace, where nothing is known (a point query there answers alpha 0, inside false), so they are unknown."""
    _, engine = shipped
    encoded = engine.encode(_sources(scene, 3))
    size = 0.6 / 8.2  # 9 x 11 x 5 voxels: the last centres at x 0.322 and z 0.329 (y 0.368 is inside)
    out = engine.voxels(
        encoded, voxel_size=size, encodings=("state_u8", "alpha_f16", "visibility_u8"), reference=reference
    )
    assert out.state.shape == (9, 11, 5)
    beyond = np.zeros(out.state.shape, bool)
    beyond[-1], beyond[:, :, -1] = True, True
    assert np.all(out.state[beyond] == STATE_UNKNOWN)
    assert np.all(out.alpha[beyond] == 0) and np.all(out.visibility[beyond] == 0)
    assert np.any(out.state[~beyond] != STATE_UNKNOWN)
    centres = out.grid.centers().reshape(*out.grid.shape, 3)[beyond]
    assert not engine.query(encoded, centres)[1].any()


def test_int8_export_is_checksummed_close_to_fp32_and_chosen_by_auto(tmp_path, sim_dataset, tiny_export):
    """`occupancy export --int8-calibration`: an int8 copy of the U-Net's graph, listed with its sha256,
    calibrated on the training scenes; the engine serves it on request (and by default), close to the fp32 graph;
    asking int8 of a folder without it is refused, naming the setting."""
    checkpoint, plain = tiny_export
    out = tmp_path / "int8"
    occupancy_main(
        [
            *("export", "--model", str(checkpoint), "--out", str(out)),
            *("--int8-calibration", str(sim_dataset), "--calibration-scenes", "1"),
        ]
    )
    manifest = load_manifest(out)
    assert manifest["int8"]["files"] == {"volume.onnx": "volume.int8.onnx"}
    assert manifest["int8"]["calibration"]["scenes"] == 1
    assert "volume.int8.onnx" in manifest["files"]
    scene = Scene.load(sim_dataset / "scene_0002")
    fp32 = OccupancyEngine(out, onnx_precision="fp32")
    int8 = OccupancyEngine(out)
    assert (fp32.onnx_precision, int8.onnx_precision) == ("fp32", "int8")
    int8_nodes = onnx.load(str(out / "volume.int8.onnx")).graph.node
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= {n.op_type for n in int8_nodes}
    # every convolution reads dequantised int8 weights but the U-Net's head, which reads its fp32 weights
    weights = {n.name: n.input[1] for n in int8_nodes if n.op_type in CONVOLUTIONS}
    fp32_weights = {name: w for name, w in weights.items() if not w.endswith("_DequantizeLinear_Output")}
    last = last_convolutions(out / "volume.onnx")
    assert fp32_weights == dict.fromkeys(last, "unet.head.weight") and len(weights) > len(last) == 1
    v32, v8 = (e.encode(_sources(scene, 3)).volume.numpy() for e in (fp32, int8))
    assert v32.shape == v8.shape and not np.array_equal(v32, v8)
    # random weights and one calibration scene: 12 % relative RMS (the trained model's int8 eval: docs/results.md)
    assert np.sqrt(((v8 - v32) ** 2).mean() / (v32**2).mean()) < 0.25
    (out / "volume.int8.onnx").write_bytes(b"corrupt")
    with pytest.raises(ModelFileError, match="volume.int8.onnx"):
        OccupancyEngine(out)
    assert OccupancyEngine(plain).onnx_precision == "fp32"
    with pytest.raises(EngineError, match="onnx_precision"):
        OccupancyEngine(plain, onnx_precision="int8")


def test_the_engine_reads_a_wide_angle_view_through_its_workspace_window(shipped):
    """A 100-degree 1280x720 view from 1.3 m: the engine's model-size camera is the window of the image that holds
    the workspace box (`camera.workspace_window`), so the box spans most of the encoder's input."""
    from occupancy.camera import intrinsics_from_fov

    _, engine = shipped
    cam = Camera(intrinsics_from_fov(1280, 720, 100.0, 640, 360), 1280, 720,
                 look_at(np.array([-1.1, 0.0, 0.7]), np.array([0.0, 0.0, 0.1])))  # fmt: skip
    image = np.random.default_rng(0).integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    model_cam = engine.encode([SourceView(image, cam)]).cameras[0]
    lo, hi = engine.workspace.bounds_min, engine.workspace.bounds_max
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    span = np.ptp(model_cam.project(corners)[0], axis=0) / [model_cam.width, model_cam.height]
    whole = cam.resized(model_cam.width, model_cam.height)
    assert np.all(span > 0.8) and np.all(
        span > 1.5 * np.ptp(whole.project(corners)[0], axis=0) / [whole.width, whole.height]
    )


def test_a_scene_is_built_from_the_most_spread_views_up_to_the_folders_scene_views(shipped, scene, tmp_path):
    """The shipped folder builds a scene from at most 3 views: of 8 views of the left eye at evenly spaced head
    poses the scene holds the 3 `most_spread_views`, and its volume is that of encoding those 3 alone. A folder whose
    manifest names no scene_views builds it from all of them; one with a bad scene_views is refused."""
    from occupancy.camera import most_spread_views

    _, engine = shipped
    assert engine.scene_views == load_manifest(DEFAULT_MODEL_DIR)["scene_views"] == 3
    names = [scene.find("eye_left", p)[0] for p in range(0, scene.num_head_poses, 2)][:8]
    sources = [SourceView(scene.rgb(n), scene.camera(n)) for n in names]
    encoded = engine.encode(sources)
    kept = most_spread_views([s.camera for s in sources], engine.workspace_centre, 3)
    assert encoded.source_indices == tuple(kept) and len(kept) == 3
    assert kept[0] == 0 and kept[-1] == len(sources) - 1  # both ends of the head's sweep
    alone = engine.encode([sources[i] for i in kept])
    assert alone.source_indices == (0, 1, 2)
    assert torch.equal(encoded.volume, alone.volume)

    folder = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["scene_views"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    uncapped = OccupancyEngine(folder, precision="fp32", onnx_precision="fp32")
    assert uncapped.scene_views == 8
    assert uncapped.encode(sources).source_indices == tuple(range(len(sources)))
    (folder / "manifest.json").write_text(json.dumps({**manifest, "scene_views": 9}))
    with pytest.raises(ModelFileError, match=r"manifest.json: scene_views: must be an integer in 1..8, got 9"):
        OccupancyEngine(folder)

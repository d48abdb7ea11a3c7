"""The distilled network and density head: `occupancy distill`'s folder, how the engine and the loader use them,
`occupancy record-eval`, and the shipped folder's served answers against its teachers'."""

import hashlib
import json
import shutil
import subprocess
import sys
from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from occupancy.config import ConfigError, ModelConfig, load_config
from occupancy.data import Scene, head_pose_index
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.model import load_checkpoint
from occupancy.model.encoder import LightEncoder
from occupancy.model.network import prepare_views
from occupancy.model.renderer import DensityMLP, NeuralField
from occupancy.model_files import DEFAULT_MODEL_DIR, ModelFileError, accuracy_summary, load_manifest
from occupancy_cli.main import DISTILL_OPTIONS
from occupancy_cli.main import main as occupancy_main
from occupancy_export.distill import DistillOptions, distill_model, distill_network

TINY = DistillOptions(
    width=16,
    layers=2,
    steps=60,
    batch=1024,
    train_scenes=1,
    parity_scenes=1,
    encoder=True,
    encoder_channels=(8, 8, 16, 16),
    encoder_strides=(2, 2, 1, 1),
    encoder_feature_steps=8,
    encoder_volume_steps=4,
    encoder_batch=2,
    encoder_scenes=1,
    encoder_volume_scenes=1,
)


@pytest.fixture(scope="module")
def distilled(tmp_path_factory, sim_dataset):
    out = tmp_path_factory.mktemp("distill") / "model"
    distill_model(DEFAULT_MODEL_DIR, sim_dataset, out, TINY, threads=2, version="9.9.9", log=lambda _: None)
    return out


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_folder_is_the_student_network_exported_plus_a_checksummed_head(distilled):
    manifest = load_manifest(distilled)  # verifies every checksum
    source = load_manifest(DEFAULT_MODEL_DIR)
    assert manifest["version"] == "9.9.9"
    assert set(manifest["files"]) == set(source["files"]) | {"density.pt"}
    for name in ("encoder.onnx", "model.pt"):
        assert _sha(distilled / name) != _sha(DEFAULT_MODEL_DIR / name), name
    assert (manifest["model_config"]["encoder_channels"], manifest["model_config"]["encoder_strides"]) == (
        [8, 8, 16, 16],
        [2, 2, 1, 1],
    )
    encoder = manifest["distilled_encoder"]
    assert encoder["teacher"]["model.pt"] == source["files"]["model.pt"]["sha256"]
    held_out = encoder["held_out"]
    assert 0.0 < held_out["volume_rel_sq_error"] and 0.0 <= held_out["occupied_iou_min"] <= 1.0
    assert encoder["ms_per_request"]["student"] > 0
    spec = manifest["density_head"]
    assert (spec["width"], spec["layers"]) == (16, 2)
    assert spec["teacher"]["sha256"] == manifest["files"]["renderer.pt"]["sha256"]
    parity = spec["parity"]
    assert 0.0 <= parity["occupied_iou_min"] <= parity["occupied_iou_mean"] <= 1.0
    assert spec["mlp_us_per_point"]["head"] > 0
    assert manifest["eval"] is None, "the teacher's checkpoint evaluation does not describe the student"
    assert "eval" not in manifest["int8"], "the teacher's served figures do not describe the new folder"
    net, ckpt = load_checkpoint(distilled / "model.pt")
    assert ckpt["distilled_from"]["sha256"] == source["files"]["model.pt"]["sha256"]
    training_config = json.loads((distilled / "training_config.json").read_text())
    assert training_config["model"]["encoder_channels"] == [8, 8, 16, 16]
    assert isinstance(net.encoder, LightEncoder)
    teacher, _ = load_checkpoint(DEFAULT_MODEL_DIR / "model.pt")
    for name, value in teacher.field.state_dict().items():
        assert torch.equal(net.field.state_dict()[name], value), "the renderer stays the teacher's"
    for name, value in teacher.unet.state_dict().items():
        assert torch.equal(net.unet.state_dict()[name], value), "the U-Net stays the teacher's"


def test_the_same_arguments_give_the_same_student(distilled, sim_dataset):
    """The student network's weights again from the same arguments (the export of them is checked against them)."""
    student, _ = distill_network(DEFAULT_MODEL_DIR, [sim_dataset], TINY, threads=2, log=lambda _: None)
    first = torch.load(distilled / "model.pt", weights_only=True)["model"]
    again = student.state_dict()
    assert again.keys() == first.keys() and all(torch.equal(again[k], first[k]) for k in first)


def test_the_folder_serves_its_student_the_onnx_graphs_of_its_checkpoint(distilled, sim_dataset):
    student = OccupancyEngine(distilled, precision="fp32", onnx_precision="fp32")
    teacher = OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32", onnx_precision="fp32")
    net, _ = load_checkpoint(distilled / "model.pt")
    scene = Scene.load(sim_dataset / "scene_0002")
    names = [scene.find("eye_left", p)[0] for p in (0, 7, 14)]
    views = prepare_views([scene.camera(n) for n in names], [scene.rgb(n) for n in names], 384, 216)
    images = (views.images.numpy() - student.mean) / student.std
    with torch.no_grad():
        expected = net.encoder(torch.from_numpy(images))
        volume = net.unet(net.cost_volume(expected, views.images, views.projection, views.image_size))
    served = student.encoder.run(None, {"images": images})[0]
    assert served.shape == tuple(expected.shape) == (3, 32, 54, 96)
    assert np.abs(served - expected.numpy()).max() <= 1e-4 * max(1.0, float(expected.abs().max()))
    assert not np.allclose(teacher.encoder.run(None, {"images": images})[0], served, atol=1e-2)
    feeds = {
        "features": served,
        "images": views.images.numpy(),
        "projection": views.projection.numpy(),
        "image_size": views.image_size.numpy(),
    }
    assert np.abs(student.neural_volume(**feeds) - volume.numpy()).max() <= 1e-3


def test_a_folder_of_the_side_graph_design_is_refused_naming_its_graph(tmp_path):
    model = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, model)
    manifest = json.loads((model / "manifest.json").read_text())
    manifest["distilled_encoder"] = {"file": "encoder.distilled.onnx", "weights": "encoder_distilled.pt"}
    (model / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match="distilled_encoder names encoder.distilled.onnx, a side graph"):
        OccupancyEngine(model)


def test_a_model_config_encoder_needs_both_layer_lists():
    config = ModelConfig.from_config(load_config("cpu"))
    assert config.encoder_channels is None and config.encoder_strides is None  # the trained FeatureEncoder
    with pytest.raises(ConfigError, match="give both encoder_channels and encoder_strides"):
        config.updated({"encoder_channels": [8, 16]})
    with pytest.raises(ConfigError, match="multiplying to 4, got \\[2, 1\\] for 3 channels"):
        config.updated({"encoder_channels": [8, 16, 16], "encoder_strides": [2, 1]})
    with pytest.raises(ConfigError, match="encoder_strides"):
        config.updated({"encoder_channels": [8, 16], "encoder_strides": [4, 1]})


def test_without_encoder_the_folder_keeps_the_teachers_network(sim_dataset, tmp_path):
    opts = replace(TINY, encoder=False)
    for out in ("head", "again"):
        distill_model(DEFAULT_MODEL_DIR, sim_dataset, tmp_path / out, opts, threads=2, log=lambda _: None)
    assert _sha(tmp_path / "again" / "density.pt") == _sha(tmp_path / "head" / "density.pt"), "the same head again"
    manifest, source = load_manifest(tmp_path / "head"), load_manifest(DEFAULT_MODEL_DIR)
    assert "distilled_encoder" not in manifest and set(manifest["files"]) == set(source["files"])
    for key in set(source) - {"density_head", "int8", "version", "files"}:
        assert manifest[key] == source[key], key
    head_free = {name: entry for name, entry in source["files"].items() if name != "density.pt"}
    assert {name: entry for name, entry in manifest["files"].items() if name != "density.pt"} == head_free
    for name in ("encoder.onnx", "volume.onnx", "volume.int8.onnx", "model.pt"):
        assert _sha(tmp_path / "head" / name) == _sha(DEFAULT_MODEL_DIR / name), name


def test_the_engine_answers_density_with_the_head_and_colour_with_the_mlp(distilled, sim_dataset):
    scene = Scene.load(sim_dataset / "scene_0002")
    sources = [SourceView(scene.rgb(n), scene.camera(n)) for n in (scene.find("eye_left", p)[0] for p in (0, 7, 14))]
    student = OccupancyEngine(distilled, precision="fp32")
    teacher = OccupancyEngine(distilled, precision="fp32", density_head=False)
    assert isinstance(student.field.density_head, DensityMLP) and teacher.field.density_head is None
    encoded = student.encode(sources)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(student.workspace.bounds_min), np.asarray(student.workspace.bounds_max)
    points = torch.from_numpy(rng.uniform(lo, hi, (4096, 3))).float()
    field = student.field
    pos = field.normalized_position(points)
    features = field.point_features(encoded.volume, pos, points, encoded.views)
    with torch.inference_mode():
        head_alpha = 1 - torch.exp(-field.density_head.density(features, pos))
        mlp_alpha = 1 - torch.exp(-field.mlp.density(features, pos))
        served = student.alpha_at(encoded, points)
        assert torch.allclose(served, head_alpha, atol=1e-5)
        assert torch.allclose(teacher.alpha_at(encoded, points), mlp_alpha, atol=1e-5)
        assert not torch.allclose(served, mlp_alpha, atol=1e-3), "a 60-step head cannot equal its teacher"
        dirs = torch.nn.functional.normalize(torch.randn(len(points), 3), dim=-1)
        sigma, rgb = field.radiance(encoded.volume, points, dirs, encoded.views)
        _, rgb_mlp = field.mlp(features, pos, dirs)
        assert torch.allclose(sigma, field.density_head.density(features, pos), atol=1e-5)
        assert torch.allclose(rgb, rgb_mlp, atol=1e-6)


def test_a_head_the_manifest_describes_must_be_there_and_intact(distilled, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(distilled, model)
    data = bytearray((model / "density.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (model / "density.pt").write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="density.pt: corrupted"):
        OccupancyEngine(model)
    manifest = json.loads((model / "manifest.json").read_text())
    del manifest["files"]["density.pt"]
    (model / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match="lists no sha256 for density.pt"):
        load_manifest(model)


def test_a_head_of_another_shape_is_refused_naming_the_file(distilled, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(distilled, model)
    manifest = json.loads((model / "manifest.json").read_text())
    manifest["density_head"]["width"] = 32  # the file holds a 16-channel head
    (model / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match="density.pt: not the density head manifest.json describes"):
        OccupancyEngine(model)


def test_a_head_must_read_the_mlps_inputs():
    field = NeuralField((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="reads 5 inputs, the MLP 11"):
        field.use_density_head(DensityMLP(5, width=48, layers=4))


def test_distill_refuses_to_overwrite_its_teacher_and_names_the_flag(tmp_path):
    model = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, model)
    run = subprocess.run(
        [sys.executable, "-m", "occupancy_cli", "distill", "--model", str(model), "--data", "x", "--out", str(model)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 1
    assert "--out" in run.stderr and "is the model folder itself" in run.stderr


def test_the_light_encoders_layers_are_command_line_options_with_encoder_only(sim_dataset, tmp_path):
    """--encoder-channels / --encoder-strides set the student's layers; without --encoder they are refused, and
    layers the model config refuses stop the command with the key before any distillation step."""
    base = ["distill", "--model", str(DEFAULT_MODEL_DIR), "--data", str(sim_dataset)]
    cases = [
        (["--encoder-channels", "8", "16"], "--encoder-channels applies with --encoder"),
        (["--encoder", "--encoder-channels", "8", "16", "--encoder-strides", "4", "1"], "encoder_strides"),
    ]
    for i, (options, problem) in enumerate(cases):
        with pytest.raises(SystemExit, match=problem):
            occupancy_main([*base, "--out", str(tmp_path / str(i)), *options])


def test_the_command_lines_options_are_the_distill_options():
    ints = {f.name: f.default for f in fields(DistillOptions) if f.type in ("int", int)}
    assert set(DISTILL_OPTIONS) == set(ints)
    for name, default in ints.items():
        assert f"(default {default})" in DISTILL_OPTIONS[name], name


@pytest.mark.skipif("density_head" not in load_manifest(DEFAULT_MODEL_DIR), reason="the shipped model has no head")
def test_the_shipped_heads_served_answers_are_its_teachers(sim_dataset):
    """The shipped head against the renderer MLP it was distilled from, served: occupied 1 cm voxels IoU >= 0.98
    and depth within 2 mm (the bounds of every fast path against the reference), from one view, three and eight."""
    scene = Scene.load(sim_dataset / "scene_0002")
    student = OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32")
    teacher = OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32", density_head=False)
    camera = scene.camera(scene.find("head_rgbd", head_pose_index(scene, "mid"))[0])
    for poses in ((7,), (0, 7, 14), (0, 2, 4, 6, 8, 10, 12, 14)):
        sources = [SourceView(scene.rgb(n), scene.camera(n)) for n in (scene.find("eye_left", p)[0] for p in poses)]
        a, b = teacher.encode(sources), student.encode(sources)
        occ_a = teacher.workspace_alpha(a, 0.01)[0] >= 0.5
        occ_b = student.workspace_alpha(b, 0.01)[0] >= 0.5
        assert int((occ_a & occ_b).sum()) / int((occ_a | occ_b).sum()) >= 0.98, poses
        d_a, d_b = teacher.depth(a, camera).depth_m, student.depth(b, camera).depth_m
        both = np.isfinite(d_a) & np.isfinite(d_b)
        assert both.sum() > 1000
        assert np.abs(d_a - d_b)[both].mean() <= 0.002, poses


def test_record_eval_writes_the_folders_own_figures_and_refuses_others(distilled, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(distilled, model)
    served = [{"predictor": "model", "setting": "left_lmr", "model_path": str(model), "onnx_precision": "int8"}]
    checkpoint = [
        {"predictor": "model", "setting": "left_lmr", "model_path": str(model / "model.pt")},
        {"predictor": "sgbm", "setting": "left_lmr"},
    ]
    any_rig = [{**served[0], "data": "heldout", "setting": "left_n3"}]
    good, good_int8, good_rigs = tmp_path / "good.json", tmp_path / "good_int8.json", tmp_path / "good_rigs.json"
    good.write_text(json.dumps({"rows": checkpoint}))
    good_int8.write_text(json.dumps({"rows": served}))
    good_rigs.write_text(json.dumps({"rows": any_rig, "datasets": [{"data": "heldout", "rig_family_file": "f.json"}]}))
    cli = [sys.executable, "-m", "occupancy_cli", "record-eval", "--model", str(model)]
    every = ["--eval", str(good), "--int8-eval", str(good_int8), "--any-rig-eval", str(good_rigs)]
    run = subprocess.run([*cli, *every], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert load_manifest(model)["int8"]["eval"]["rows"] == served
    assert load_manifest(model)["int8"]["any_rig_eval"]["rows"] == any_rig
    assert load_manifest(model)["eval"]["rows"] == checkpoint
    assert [(e["evaluation"], e["rig_family_file"]) for e in accuracy_summary(load_manifest(model))] == [
        ("int8.eval", None),
        ("int8.any_rig_eval", "f.json"),
    ]
    for flag, problem, row in (  # the refusals in this process: the same main() as the command's
        ("--int8-eval", "evaluate", {"model_path": str(distilled)}),
        ("--int8-eval", "served in", {"onnx_precision": "fp32"}),
        ("--int8-eval", "no rows of the model", {"predictor": "sgbm"}),
        ("--any-rig-eval", "evaluate", {"model_path": str(distilled)}),
        ("--any-rig-eval", "served in", {"onnx_precision": "fp32"}),
        ("--any-rig-eval", "drawn from a rig family", {}),  # no dataset of a rig family: not an any-rig eval
        ("--eval", "evaluate", {"model_path": str(model)}),
        ("--eval", "of a served folder", {"model_path": str(model / "model.pt"), "onnx_precision": "fp32"}),
    ):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({"rows": [{**served[0], **row}]}))
        with pytest.raises(SystemExit) as refused:
            occupancy_main(["record-eval", "--model", str(model), flag, str(bad)])
        message = str(refused.value.code)
        assert message.startswith("occupancy record-eval: ") and problem in message and "bad.json" in message, flag
        assert "current directory" not in message  # every model_path here is absolute
    bad.write_text(json.dumps({"rows": [{**served[0], "model_path": "runs/elsewhere"}]}))
    with pytest.raises(SystemExit, match="a relative model_path is read from the current directory"):
        occupancy_main(["record-eval", "--model", str(model), "--int8-eval", str(bad)])
    bad.write_text(json.dumps({"rows": [served[0], "not a row"]}))
    with pytest.raises(SystemExit, match="'rows' must be a list of result objects"):
        occupancy_main(["record-eval", "--model", str(model), "--int8-eval", str(bad)])
    with pytest.raises(SystemExit) as refused:
        occupancy_main(["record-eval", "--model", str(model)])
    assert "give --eval, --int8-eval, --any-rig-eval or several" in str(refused.value.code)
    assert load_manifest(model)["int8"]["eval"]["rows"] == served


def test_the_students_views_are_cropped_as_the_engine_crops_them(sim_dataset):
    """A far, wide-angle source (the box fills a small part of its image): the distiller's model-size views are the
    engine's, crop included, so the student learns from the inputs it will be served."""
    from occupancy.camera import intrinsics_from_fov
    from occupancy_client.protocol import look_at
    from occupancy_export.distill import _model_size_views

    engine = OccupancyEngine(DEFAULT_MODEL_DIR, precision="fp32", onnx_precision="fp32")
    scene = Scene.load(sim_dataset / "scene_0002")
    name = scene.find("eye_left", 7)[0]
    eye = scene.camera(name)
    K = intrinsics_from_fov(eye.width, eye.height, 100.0, eye.width / 2, eye.height / 2)
    wide = replace(eye, K=K, T_world_cam=look_at(np.array([-1.1, 0.0, 0.7]), np.array([0.0, 0.0, 0.1])))
    scene.cameras[name] = replace(scene.cameras[name], camera=wide)
    images_u8, views = _model_size_views(engine, scene, [name], [scene.rgb(name)])
    served = engine.encode([SourceView(scene.rgb(name), wide)]).views
    whole = wide.resized(engine.image_width, engine.image_height)
    assert not np.allclose(views.cameras[0].K, whole.K), "the view is cropped before the resize"
    assert torch.equal(views.projection, served.projection)
    assert torch.equal(images_u8, (served.images * 255).round().to(torch.uint8))

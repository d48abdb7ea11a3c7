"""The distilled encoder and density head: `occupancy distill`'s folder, how the engine and the loader use them, and
the shipped folder's served answers against its teachers'."""

import hashlib
import json
import shutil
import subprocess
import sys
from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from occupancy.data import Scene, head_pose_index
from occupancy.engine import OccupancyEngine, SourceView
from occupancy.model.encoder import LightEncoder
from occupancy.model.network import prepare_views
from occupancy.model.renderer import DensityMLP, NeuralField
from occupancy.model_files import DEFAULT_MODEL_DIR, ModelFileError, load_manifest
from occupancy_cli.main import DISTILL_OPTIONS
from occupancy_export.distill import DistillOptions, distill_model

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
ENCODER_FILES = {"encoder.distilled.onnx", "encoder_distilled.pt"}


@pytest.fixture(scope="module")
def distilled(tmp_path_factory, sim_dataset):
    out = tmp_path_factory.mktemp("distill") / "model"
    distill_model(DEFAULT_MODEL_DIR, sim_dataset, out, TINY, threads=2, version="9.9.9", log=lambda _: None)
    return out


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_folder_is_the_model_plus_a_checksummed_encoder_and_head(distilled):
    manifest = load_manifest(distilled)  # verifies every checksum
    source = load_manifest(DEFAULT_MODEL_DIR)
    assert manifest["version"] == "9.9.9"
    assert set(manifest["files"]) == set(source["files"]) | {"density.pt"} | ENCODER_FILES
    for name in set(source["files"]) - {"density.pt"} - ENCODER_FILES:
        assert _sha(distilled / name) == _sha(DEFAULT_MODEL_DIR / name), name
    encoder = manifest["distilled_encoder"]
    assert (encoder["channels"], encoder["strides"]) == ([8, 8, 16, 16], [2, 2, 1, 1])
    assert encoder["teacher"]["sha256"] == source["files"]["encoder.onnx"]["sha256"]
    assert 0.0 < encoder["held_out"]["volume_rel_sq_error"] and encoder["ms_per_request"]["student"] > 0
    spec = manifest["density_head"]
    assert (spec["width"], spec["layers"]) == (16, 2)
    assert spec["teacher"]["sha256"] == source["files"]["renderer.pt"]["sha256"]
    parity = spec["parity"]
    assert 0.0 <= parity["occupied_iou_min"] <= parity["occupied_iou_mean"] <= 1.0
    assert spec["mlp_us_per_point"]["head"] > 0
    assert "eval" not in manifest.get("int8", {}), "the teacher's served figures do not describe the new folder"


def test_the_same_arguments_write_the_same_weights(distilled, sim_dataset, tmp_path):
    distill_model(DEFAULT_MODEL_DIR, sim_dataset, tmp_path / "again", TINY, threads=2, log=lambda _: None)
    for name in ("density.pt", "encoder_distilled.pt"):
        assert _sha(tmp_path / "again" / name) == _sha(distilled / name), name


def test_the_engine_encodes_with_the_distilled_encoder_its_onnx_graph_of_the_weights(distilled, sim_dataset):
    student = OccupancyEngine(distilled, precision="fp32", onnx_precision="fp32")
    teacher = OccupancyEngine(distilled, precision="fp32", onnx_precision="fp32", distilled_encoder=False)
    assert student.onnx_files["encoder.onnx"] == "encoder.distilled.onnx"
    assert teacher.onnx_files["encoder.onnx"] == "encoder.onnx"
    spec = student.manifest["distilled_encoder"]
    encoder = LightEncoder(tuple(spec["channels"]), tuple(spec["strides"]), spec["out_channels"])
    encoder.load_state_dict(torch.load(distilled / spec["weights"], weights_only=True))
    scene = Scene.load(sim_dataset / "scene_0002")
    names = [scene.find("eye_left", p)[0] for p in (0, 7, 14)]
    views = prepare_views([scene.camera(n) for n in names], [scene.rgb(n) for n in names], 384, 216)
    images = (views.images.numpy() - student.mean) / student.std
    with torch.no_grad():
        expected = encoder.eval()(torch.from_numpy(images)).numpy()
    served = student.encoder.run(None, {"images": images})[0]
    assert served.shape == expected.shape == (3, 32, 54, 96)
    assert np.abs(served - expected).max() <= 1e-4 * max(1.0, np.abs(expected).max())
    assert not np.allclose(teacher.encoder.run(None, {"images": images})[0], served, atol=1e-2)


def test_a_distilled_encoder_the_manifest_describes_must_be_listed(distilled, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(distilled, model)
    manifest = json.loads((model / "manifest.json").read_text())
    del manifest["files"]["encoder.distilled.onnx"]
    (model / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match="lists no sha256 for encoder.distilled.onnx"):
        load_manifest(model)


def test_without_encoder_the_folder_keeps_the_teachers_encoder(sim_dataset, tmp_path):
    opts = replace(TINY, encoder=False)
    distill_model(DEFAULT_MODEL_DIR, sim_dataset, tmp_path / "head", opts, threads=2, log=lambda _: None)
    manifest = load_manifest(tmp_path / "head")
    assert "distilled_encoder" not in manifest and not ENCODER_FILES & set(manifest["files"])
    assert not any((tmp_path / "head" / name).exists() for name in ENCODER_FILES)
    assert OccupancyEngine(tmp_path / "head").onnx_files["encoder.onnx"] == "encoder.onnx"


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
        field.use_density_head(DensityMLP(5))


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


def test_record_eval_writes_the_folders_own_served_figures_and_refuses_others(distilled, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(distilled, model)
    rows = [{"predictor": "model", "setting": "left_lmr", "model_path": str(model), "onnx_precision": "int8"}]
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"rows": rows}))
    cli = [sys.executable, "-m", "occupancy_cli", "record-eval", "--model", str(model), "--int8-eval"]
    run = subprocess.run([*cli, str(good)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert load_manifest(model)["int8"]["eval"]["rows"] == rows
    for problem, row in (
        ("evaluate", {"model_path": str(distilled)}),
        ("served in", {"onnx_precision": "fp32"}),
        ("no rows of the model", {"predictor": "sgbm"}),
    ):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({"rows": [{**rows[0], **row}]}))
        run = subprocess.run([*cli, str(bad)], capture_output=True, text=True, timeout=120)
        assert run.returncode == 1 and problem in run.stderr and "bad.json" in run.stderr
    assert load_manifest(model)["int8"]["eval"]["rows"] == rows

"""The serving model folder: encoder.onnx, volume.onnx, renderer.pt (and a distilled density.pt) and manifest.json
with sha256 of each.

`load_manifest` verifies every checksum and refuses a corrupted, missing or mismatched file with a message naming it.
The shipped model is package data of `occupancy` (occupancy/models/default), so an installed wheel serves it as a
checkout does; `--model` / `OCCUPANCY_MODEL_DIR` point elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import math
from importlib import resources
from pathlib import Path

MODEL_FILES = ("encoder.onnx", "volume.onnx", "renderer.pt")
DENSITY_HEAD_FILE = "density.pt"  # optional: a distilled density head, listed in files and in "density_head"
# A folder on disk (the engine opens its files by path): pip installs packages as files, not zipped.
DEFAULT_MODEL_DIR = Path(str(resources.files("occupancy") / "models" / "default"))


class ModelFileError(RuntimeError):
    """A model folder that cannot be served; the message names the file."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_entry(path: Path) -> dict:
    """The manifest's entry for one model file: its sha256 and size."""
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def _positive_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def _positive_integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def check_manifest(path: Path, manifest) -> None:
    """ModelFileError at `path` unless the manifest has the shape the engine reads: an object whose `files` name
    files of the folder itself, each with a sha256; `model_config`; a workspace box (3 finite numbers per corner,
    bounds_min below bounds_max); positive `sample_spacing` and `cost_volume_voxel_size`; an image size of
    positive integers; `max_views` and `scene_views`, where given, positive integers."""
    if not isinstance(manifest, dict):
        raise ModelFileError(path, f"must hold a JSON object, got {type(manifest).__name__}")
    files = manifest.get("files")
    if not isinstance(files, dict):
        raise ModelFileError(path, "files: must be an object of file name -> {sha256, bytes}")
    for name, entry in files.items():
        if name in ("", ".", "..") or Path(name).name != name:
            raise ModelFileError(path, f"files: {name!r} is not the name of a file in the model folder")
        if not (isinstance(entry, dict) and isinstance(entry.get("sha256"), str)):
            raise ModelFileError(path, f"files.{name}: must be an object with a sha256 string")
    if not isinstance(manifest.get("model_config"), dict):
        raise ModelFileError(path, "model_config: missing or not an object")
    for key in ("sample_spacing", "cost_volume_voxel_size"):
        if not _positive_number(manifest.get(key)):
            raise ModelFileError(path, f"{key}: must be a positive number of metres, got {manifest.get(key)!r}")
    workspace = manifest.get("workspace")
    corners = [workspace.get(k) if isinstance(workspace, dict) else None for k in ("bounds_min", "bounds_max")]
    if not all(
        isinstance(c, list) and len(c) == 3 and all(isinstance(v, int | float) and math.isfinite(v) for v in c)
        for c in corners
    ) or not all(lo < hi for lo, hi in zip(*corners, strict=True)):
        problem = f"workspace: must hold bounds_min below bounds_max, 3 numbers each, got {workspace!r}"
        raise ModelFileError(path, problem)
    image = manifest.get("image")
    sizes = [image.get(k) if isinstance(image, dict) else None for k in ("width", "height")]
    if not all(_positive_integer(v) for v in sizes):
        raise ModelFileError(path, f"image: must hold a width and a height in pixels; got {image!r}")
    for key in ("max_views", "scene_views"):
        views = manifest.get(key)
        if views is not None and not _positive_integer(views):
            raise ModelFileError(path, f"{key}: must be a positive integer, got {views!r}")


def load_manifest(model_dir: Path | str) -> dict:
    """Read manifest.json, check its shape (`check_manifest`) and verify the sha256 of every listed file."""
    model_dir = Path(model_dir)
    path = model_dir / "manifest.json"
    if model_dir.exists() and not model_dir.is_dir():
        raise ModelFileError(model_dir, "is a file, not a model folder")
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelFileError(path, "missing: not a model folder (expected manifest.json)") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ModelFileError(path, f"invalid JSON ({e})") from None
    except OSError as e:
        raise ModelFileError(path, f"cannot be read ({e.strerror or e})") from None
    check_manifest(path, manifest)
    files = manifest["files"]
    if "file" in (manifest.get("distilled_encoder") or {}):
        raise ModelFileError(
            path,
            f"distilled_encoder names {manifest['distilled_encoder']['file']}, a side graph no longer served: distil "
            "the encoder again (occupancy distill --encoder writes the student network as a model of its own)",
        )
    required = MODEL_FILES + ((DENSITY_HEAD_FILE,) if "density_head" in manifest else ())
    for name in required:
        if name not in files:
            raise ModelFileError(path, f"lists no sha256 for {name}")
    for name, entry in files.items():
        f = model_dir / name
        if not f.is_file():
            raise ModelFileError(f, "missing" if not f.exists() else "not a file")
        digest = sha256_file(f)
        if digest != entry["sha256"]:
            raise ModelFileError(
                f, f"corrupted or mismatched: sha256 {digest[:12]}... != manifest {entry['sha256'][:12]}..."
            )
    return manifest


SGBM_PREDICTOR = "OpenCV StereoSGBM (eye pair, mid)"  # the predictor of occupancy.evaluate's StereoSGBM rows


def accuracy_summary(manifest: dict) -> list[dict]:
    """The figures recorded in a model folder's manifest, one entry per evaluated dataset: those of int8.eval (the
    folder as served, on the default rig's eval scenes) and of int8.any_rig_eval (the default rig and rig-family
    sets, held-out ones among them: 1 to 8 views, static cameras only, pose error); without int8 figures, the
    checkpoint's (`eval`). Each entry: {"evaluation": the manifest key, "data", "rig_family_file" (None: one
    rig), "seed" (of the simulated scenes; a default-family set with a held-out set's seed holds the same scenes
    through in-family rigs), "scenes", "settings": {setting: {"model_mae_depth_m", "model_mae_occluded_m", "model_iou",
    "sgbm_mae_depth_m"}}}, the errors in metres, None where the evaluation holds no such figure (SGBM always reads
    the mid-pose eye pair, so its figure is the same in every setting of a dataset). Parts of the manifest that are
    not shaped as `occupancy eval` writes them are left out: GET /model reports this for any folder the engine
    loads."""
    int8 = manifest.get("int8") if isinstance(manifest.get("int8"), dict) else {}
    sources = [("int8.eval", int8.get("eval")), ("int8.any_rig_eval", int8.get("any_rig_eval"))]
    if not any(isinstance(results, dict) for _, results in sources):
        sources = [("eval", manifest.get("eval"))]
    return [entry for key, results in sources if isinstance(results, dict) for entry in _dataset_figures(key, results)]


def _dataset_figures(key: str, results: dict) -> list[dict]:
    datasets, rows = results.get("datasets"), results.get("rows")
    metas = {
        str(meta.get("data")): meta
        for meta in (datasets if isinstance(datasets, list) else [])
        if isinstance(meta, dict)
    }
    entries: dict[str, dict] = {}
    for row in rows if isinstance(rows, list) else []:
        if not isinstance(row, dict):
            continue
        data, setting, predictor = row.get("data"), str(row.get("setting")), str(row.get("predictor"))
        meta = metas.get(str(data), {})
        entry = entries.setdefault(
            str(data),
            {
                "evaluation": key,
                "data": data if data is None else str(data),
                "rig_family_file": meta.get("rig_family_file")
                if isinstance(meta.get("rig_family_file"), str)
                else None,
                "seed": meta.get("seed") if type(meta.get("seed")) is int else None,
                "scenes": meta.get("scenes", row.get("scenes")),
                "settings": {},
            },
        )
        figures = entry["settings"].setdefault(
            setting,
            {"model_mae_depth_m": None, "model_mae_occluded_m": None, "model_iou": None, "sgbm_mae_depth_m": None},
        )
        if predictor == "model":
            figures["model_mae_depth_m"] = row.get("mae_depth_m")
            figures["model_mae_occluded_m"] = row.get("mae_occluded_m")
            figures["model_iou"] = row.get("iou")
        elif predictor == SGBM_PREDICTOR:
            figures["sgbm_mae_depth_m"] = row.get("mae_depth_m")
    return list(entries.values())

"""Rig families: `occupancy simulate --rig-family FILE` draws a new rig per scene from a family's ranges.

A family file (occupancy/sim/rig_family.json, schema occupancy.sim.schema.Family) holds the fixed sections of a rig
(workspace, table, render, physics without objects_per_scene), the lighting ranges (drawn per scene as for any
rig), and ranges for the head, the head cameras, the static cameras and the objects. `draw_rig` turns it into a
plain rig dict (schema occupancy.sim.schema.Rig) that generate_scene renders and writes to the scene's rig.json.

The draw comes first from the scene's own RNG, `np.random.default_rng([seed, index])`, so a scene's rig is fixed
by (seed, index): `scene_rig(family, seed, index)` reproduces it without rendering. Every drawn float is rounded to
ROUND decimals, so that the rig.json written beside cameras.json is exactly the rig the scene was rendered with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occupancy.sim.schema import read_json, strip_docs, validate_family, validate_rig

DEFAULT_FAMILY = Path(__file__).with_name("rig_family.json")
HELDOUT_FAMILY = Path(__file__).with_name("rig_family_heldout.json")
ROUND = 6


def load_family(path: Path | str | None = None) -> dict:
    """A validated rig family (as written); `path` None -> the shipped rig_family.json. RigError when unusable."""
    path = DEFAULT_FAMILY if path is None else Path(path)
    return validate_family(read_json(path), path)


def _r(x: float) -> float:
    return round(float(x), ROUND) + 0.0


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    return _r(rng.uniform(float(lo_hi[0]), float(lo_hi[1])))


def _integer(rng: np.random.Generator, lo_hi) -> int:
    return int(rng.integers(int(lo_hi[0]), int(lo_hi[1]) + 1))


def draw_lens(rng: np.random.Generator, lens: dict) -> dict:
    """width, height, hfov_deg of a lens drawn from a family "lens" entry (principal offsets drawn per camera)."""
    step = int(lens["width_step_px"])
    lo, hi = -(-int(lens["width_px"][0]) // step), int(lens["width_px"][1]) // step
    width = step * int(rng.integers(lo, hi + 1))
    aw, ah = (int(x) for x in lens["aspect_ratios"][int(rng.integers(len(lens["aspect_ratios"])))].split(":"))
    height = max(8, round(width * ah / aw))
    return {"width": width, "height": height, "hfov_deg": _uniform(rng, lens["hfov_deg"])}


def _principal_offset(rng: np.random.Generator, lens: dict) -> list[float]:
    return [_uniform(rng, lens["principal_offset_px"]), _uniform(rng, lens["principal_offset_px"])]


def _odd_poses(rng: np.random.Generator, lo_hi) -> int:
    """An odd pose count in the range (the middle pose then looks at the pan centre); any count if none is odd."""
    choices = [n for n in range(int(lo_hi[0]), int(lo_hi[1]) + 1) if n % 2 == 1] or list(
        range(int(lo_hi[0]), int(lo_hi[1]) + 1)
    )
    return choices[int(rng.integers(len(choices)))]


def draw_rig(family: dict, rng: np.random.Generator) -> dict:
    """A rig dict drawn from `family` (its ranges; see rig_family.json's _doc fields) with `rng`."""
    fam = strip_docs(family)
    ws = fam["workspace"]
    lo, hi = np.asarray(ws["bounds_min"], float), np.asarray(ws["bounds_max"], float)
    centre = (lo + hi) / 2
    bottom = np.array([centre[0], centre[1], lo[2]])

    # head: pivot, then tilt and pan centre aimed at the box, then the neck and the cameras on it
    h = fam["head"]
    pivot = np.array([_uniform(rng, h["pivot_x"]), _uniform(rng, h["pivot_y"]), _uniform(rng, h["pivot_z"])])
    horizontal = float(np.hypot(*(bottom[:2] - pivot[:2])))
    tilt = np.degrees(np.arctan2(pivot[2] - bottom[2], horizontal)) + rng.uniform(*h["tilt_offset_deg"])
    pan_centre = np.degrees(np.arctan2(centre[1] - pivot[1], centre[0] - pivot[0]))
    pan_centre += rng.uniform(*h["pan_centre_offset_deg"])
    half = rng.uniform(*h["pan_half_range_deg"])
    num_poses = _odd_poses(rng, h["num_poses"])
    neck = rng.uniform(*h["neck_length_m"])
    neck_el = np.deg2rad(rng.uniform(*h["neck_elevation_deg"]))
    up, forward = neck * np.sin(neck_el), neck * np.cos(neck_el)
    baseline = rng.uniform(*h["eye_baseline_m"])
    rgbd_above = rng.uniform(*h["rgbd_above_eyes_m"])
    eyes = draw_lens(rng, h["eyes"])  # one lens for both eyes: a stereo pair
    rgbd = draw_lens(rng, h["head_rgbd"])
    offsets = {
        "eye_left": [-baseline / 2, -up, forward],
        "eye_right": [baseline / 2, -up, forward],
        "head_rgbd": [0.0, -up - rgbd_above, forward],
    }
    head_cameras = {}
    for kind in ("eye_left", "eye_right", "head_rgbd"):
        lens, spec = (h["head_rgbd"], rgbd) if kind == "head_rgbd" else (h["eyes"], eyes)
        head_cameras[kind] = {
            "role": kind,
            **spec,
            "offset": [_r(x) for x in offsets[kind]],
            "principal_offset_px": _principal_offset(rng, lens),
        }

    # static cameras on a band around the box centre, each looking at a point near it
    s = fam["static_cameras"]
    statics = []
    for i in range(_integer(rng, s["count"])):
        d = rng.uniform(*s["distance_m"])
        el = np.deg2rad(rng.uniform(*s["elevation_deg"]))
        az = np.deg2rad(rng.uniform(*s["azimuth_deg"]))
        eye = centre + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        j = float(s["target_jitter_m"])
        target = centre + rng.uniform(-j, j, 3)
        statics.append(
            {
                "name": f"static_{i}",
                **draw_lens(rng, s["lens"]),
                "eye": [_r(x) for x in eye],
                "target": [_r(x) for x in target],
                "principal_offset_px": _principal_offset(rng, s["lens"]),
            }
        )

    o = fam["objects"]
    physics = {**fam["physics"], "objects_per_scene": _integer(rng, o["per_scene"])}
    rig = {
        "_doc": "A rig drawn from a rig family (occupancy/sim/family.py); schema: docs/own_rig.md.",
        "workspace": fam["workspace"],
        "table": fam["table"],
        "render": fam["render"],
        "lighting": fam["lighting"],
        "physics": physics,
        "head": {
            "pivot": [_r(x) for x in pivot],
            "tilt_deg": _r(tilt),
            "yaw_min_deg": _r(pan_centre - half),
            "yaw_max_deg": _r(pan_centre + half),
            "num_poses": num_poses,
        },
        "head_cameras": head_cameras,
        "static_cameras": {"cameras": statics},
        "objects": {"types": o["types"], "scale": o["scale"]},
    }
    return rig


def scene_rig(family: dict, seed: int, index: int, path: Path | str | None = None) -> dict:
    """The rig of scene `index` of a `--rig-family` dataset with `seed` (validated; no rendering)."""
    rig = draw_rig(family, np.random.default_rng([seed, index]))
    return validate_rig(rig, f"{path or 'rig family'} (scene {index}, seed {seed})")

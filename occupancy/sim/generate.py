"""Dataset generator: `occupancy simulate --out DIR --scenes 60 --seed 0`.

Per scene (RNG `np.random.default_rng([seed, scene_index])`, its own pybullet DIRECT client):
  1. a textured table (top at z = 0) and floor, and a light drawn from rig.json "lighting";
  2. every rig camera rendered without objects -> empty/<cam>.png;
  3. `objects_per_scene` objects dropped one at a time and settled by physics; an object that leaves the
     workspace box is removed and a new one drawn;
  4. every camera rendered again -> rgb/, depth/ (16-bit mm z-depth), seg/ (0 table/background, k = objects[k-1]);
  5. ground truth occupancy.npz (`labels` uint8 (nx, ny, nz), `origin`, `voxel_size`) and cameras.json.
Output is byte-identical for a given seed: no time-based state, fixed float rounding, zip entries with a fixed date.

`--rig-family FILE` (generate_dataset(family_path=...)): before step 1 a new rig is drawn from the family with the
scene's RNG (occupancy/sim/family.py) and written to the scene folder as rig.json; dataset.json records the family.
The fixed rig draws nothing extra, so its scenes are the same bytes as before families existed.
"""

from __future__ import annotations

import io
import json
import multiprocessing as mp
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pybullet as p

from occupancy.data import DataError, SceneCamera, write_depth, write_labels, write_rgb
from occupancy.grid import WorkspaceGrid
from occupancy.sim import objects as so
from occupancy.sim.render import Lighting, render
from occupancy.sim.rig import load_rig, principal_shift, rig_cameras, workspace_grid
from occupancy_client.protocol import SCENE_FILE

ROUND = 8  # decimals of floats in cameras.json


def _rounded(x):
    if isinstance(x, float):
        return round(x, ROUND) + 0.0  # + 0.0 turns -0.0 into 0.0
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_rounded(v) for v in x]
    if isinstance(x, np.generic):
        return _rounded(x.item())
    return x


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(_rounded(obj), indent=1) + "\n")


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Like np.savez_compressed, but reproducible: fixed zip entry dates and order."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in arrays:
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            data = io.BytesIO()
            np.lib.format.write_array(data, np.asarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, data.getvalue())
    path.write_bytes(buf.getvalue())


def split_names(names: list[str]) -> dict[str, list[str]]:
    """First 2/3 train, last 1/3 eval (at least one eval scene when there are two or more)."""
    n_eval = max(len(names) // 3, 1 if len(names) > 1 else 0)
    return {"train": names[: len(names) - n_eval], "eval": names[len(names) - n_eval :]}


# ---------------------------------------------------------------- scene construction


def _textured_body(
    client: int,
    mesh: so.MeshData,
    tmp: Path,
    stem: str,
    texture: np.ndarray | None,
    color,
    collision: int,
    mass: float,
    position,
    orientation=(0, 0, 0, 1),
    mesh_scale=(1.0, 1.0, 1.0),
) -> int:
    obj = mesh.write_obj(tmp / f"{stem}.obj")
    rgba = [1.0, 1.0, 1.0, 1.0] if texture is not None else [*color, 1.0]
    vis = p.createVisualShape(
        p.GEOM_MESH, fileName=str(obj), meshScale=list(mesh_scale), rgbaColor=rgba, physicsClientId=client
    )
    body = p.createMultiBody(
        mass, collision, vis, basePosition=list(position), baseOrientation=list(orientation), physicsClientId=client
    )
    if texture is not None:
        tex = p.loadTexture(str(so.write_texture(tmp / f"{stem}.png", texture)), physicsClientId=client)
        p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=rgba, physicsClientId=client)
    return body


def build_table(client: int, rig: dict, rng: np.random.Generator, tmp: Path) -> list[int]:
    """Textured table top (top face at z = 0) and floor; returns their body ids."""
    t = rig["table"]
    lo, hi = np.asarray(t["top_min"], float), np.asarray(t["top_max"], float)
    size = np.array([hi[0] - lo[0], hi[1] - lo[1], t["thickness"]])
    centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, -t["thickness"] / 2]
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(size / 2), physicsClientId=client)
    table = _textured_body(
        client, so.box_mesh(*size), tmp, "table", so.wood_texture(rng, t["texture_px"]), None, col, 0.0, centre
    )
    fs = float(t["floor_half_size"])
    fcol = p.createCollisionShape(p.GEOM_BOX, halfExtents=[fs, fs, 0.01], physicsClientId=client)
    floor = _textured_body(
        client,
        so.box_mesh(2 * fs, 2 * fs, 0.02),
        tmp,
        "floor",
        so.floor_texture(rng, t["floor_texture_px"]),
        None,
        fcol,
        0.0,
        [0.0, 0.0, t["floor_z"] - 0.01],
    )
    for b in (table, floor):
        p.changeDynamics(b, -1, lateralFriction=0.8, restitution=0.0, physicsClientId=client)
    return [table, floor]


def add_object(client: int, spec: so.ObjectSpec, tmp: Path, stem: str, position, orientation) -> int:
    """Create a dynamic body for `spec` (native collision shape for primitives, convex hull for meshes)."""
    s = spec.size
    scale = (1.0, 1.0, 1.0)
    if spec.kind == "box":
        col = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[s["x"] / 2, s["y"] / 2, s["z"] / 2], physicsClientId=client
        )
    elif spec.kind == "cylinder":
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=s["radius"], height=s["height"], physicsClientId=client)
    elif spec.kind == "sphere":
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=s["radius"], physicsClientId=client)
    else:
        scale = (spec.scale,) * 3
        obj = so.object_mesh(spec).write_obj(tmp / f"{stem}_col.obj")
        col = p.createCollisionShape(p.GEOM_MESH, fileName=str(obj), meshScale=list(scale), physicsClientId=client)
    texture = None
    if spec.texture is not None:
        texture = so.make_texture(spec.texture, spec.color, spec.color2, spec.texture_seed)
    mass = float(np.clip(so.DENSITY * spec.volume, 0.05, 1.0))
    body = _textured_body(
        client, so.object_mesh(spec), tmp, stem, texture, spec.color, col, mass, position, orientation, scale
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=0.7,
        rollingFriction=0.002,
        spinningFriction=0.002,
        restitution=0.0,
        linearDamping=0.1,
        angularDamping=0.2,
        physicsClientId=client,
    )
    return body


def _random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (x, y, z, w) (Shoemake)."""
    u1, u2, u3 = rng.uniform(0, 1, 3)
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    return np.array(
        [a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2), b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)]
    )


def settle(client: int, bodies: list[int], phys: dict) -> int:
    """Step until every body rests for `rest_steps` steps or `max_steps`; returns the steps taken."""
    calm = 0
    for step in range(1, int(phys["max_steps"]) + 1):
        p.stepSimulation(physicsClientId=client)
        moving = False
        for b in bodies:
            lin, ang = p.getBaseVelocity(b, physicsClientId=client)
            if np.linalg.norm(lin) > phys["rest_linear"] or np.linalg.norm(ang) > phys["rest_angular"]:
                moving = True
                break
        calm = 0 if moving else calm + 1
        if calm >= phys["rest_steps"]:
            return step
    return int(phys["max_steps"])


def object_vertices_world(client: int, spec: so.ObjectSpec, body: int) -> np.ndarray:
    """The visual mesh's vertices (N, 3) in the world at the body's current pose (exact, unlike getAABB)."""
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    v = so.object_mesh(spec).vertices * (spec.scale if spec.kind == "mesh" else 1.0)
    return v @ so.quat_to_matrix(quat).T + np.asarray(pos)


def _inside_workspace(client: int, spec: so.ObjectSpec, body: int, grid: WorkspaceGrid, tol: float) -> bool:
    v = object_vertices_world(client, spec, body)
    lo, hi = v.min(0), v.max(0)
    return bool(np.all(lo >= np.asarray(grid.bounds_min) - tol) and np.all(hi <= np.asarray(grid.bounds_max) + tol))


def drop_objects(
    client: int, rig: dict, rng: np.random.Generator, tmp: Path, grid: WorkspaceGrid
) -> tuple[list[tuple[so.ObjectSpec, int]], int]:
    """Drop objects one at a time until `objects_per_scene` rest inside the workspace box.

    Returns [(spec, body)] in drop order and the number of objects drawn (attempts)."""
    phys = rig["physics"]
    draw = so.ObjectDraw.from_rig(rig)
    placed: list[tuple[so.ObjectSpec, int]] = []
    attempts = 0
    fmin, fmax = np.asarray(phys["drop_footprint_min"]), np.asarray(phys["drop_footprint_max"])
    while len(placed) < int(phys["objects_per_scene"]) and attempts < int(phys["max_attempts"]):
        attempts += 1
        spec = so.sample_object(rng, draw)
        xy = rng.uniform(fmin, fmax)
        top = max([0.0] + [object_vertices_world(client, s, b)[:, 2].max() for s, b in placed])
        z = top + spec.bounding_radius + float(phys["drop_clearance"])
        body = add_object(client, spec, tmp, f"obj{attempts:03d}", [xy[0], xy[1], z], _random_quaternion(rng))
        placed.append((spec, body))
        settle(client, [b for _, b in placed], phys)
        keep = []
        for s, b in placed:
            if _inside_workspace(client, s, b, grid, float(phys["out_tolerance"])):
                keep.append((s, b))
            else:
                p.removeBody(b, physicsClientId=client)
        if len(keep) < len(placed):  # something left: let the rest settle again
            placed = keep
            if placed:
                settle(client, [b for _, b in placed], phys)
    return placed, attempts


# ---------------------------------------------------------------- one scene


def camera_record(sc: SceneCamera) -> dict:
    d = sc.camera.to_dict()
    return {"name": d.pop("name"), "role": sc.role, "head_pose": sc.head_pose, **d}


def generate_scene(
    out: Path,
    index: int,
    seed: int,
    rig: dict | None,
    shadows: bool = False,
    preview: bool = False,
    family: dict | None = None,
) -> dict:
    """Render scene `index` into out/scene_{index:04d}; returns its object statistics.

    With a rig `family` (and `rig` None) the scene's rig is drawn first from the scene's RNG
    (occupancy.sim.family.draw_rig) and written to the scene folder's rig.json."""
    name = f"scene_{index:04d}"
    root = out / name
    if root.exists():
        shutil.rmtree(root)
    rng = np.random.default_rng([seed, index])
    if family is not None:
        from occupancy.sim.family import draw_rig
        from occupancy.sim.schema import validate_rig

        rig = validate_rig(draw_rig(family, rng), f"rig drawn for {name} (seed {seed})")
    grid = workspace_grid(rig)
    cams = rig_cameras(rig)
    near, far = float(rig["render"]["near"]), float(rig["render"]["far"])
    phys = rig["physics"]
    client = p.connect(p.DIRECT)
    try:
        p.resetSimulation(physicsClientId=client)
        p.setPhysicsEngineParameter(
            fixedTimeStep=float(phys["time_step"]),
            numSolverIterations=int(phys["solver_iterations"]),
            deterministicOverlappingPairs=1,
            physicsClientId=client,
        )
        p.setGravity(0, 0, float(phys["gravity"]), physicsClientId=client)
        with tempfile.TemporaryDirectory(prefix="occsim_") as tmpdir:
            tmp = Path(tmpdir)
            static = build_table(client, rig, rng, tmp)
            light = Lighting.sample(rig["lighting"], rng)
            for sc in cams:
                shift = principal_shift(rig, sc.camera)
                rgb, _, _ = render(client, sc.camera, light, near, far, shadows, segmentation=False, shift=shift)
                write_rgb(root / "empty" / f"{sc.name}.png", rgb)
            placed, attempts = drop_objects(client, rig, rng, tmp, grid)
            poses = [p.getBasePositionAndOrientation(b, physicsClientId=client) for _, b in placed]
            lut = {b: k + 1 for k, (_, b) in enumerate(placed)}
            for b in static:
                lut[b] = 0
            views = {}
            for sc in cams:
                rgb, depth, seg_raw = render(
                    client, sc.camera, light, near, far, shadows, shift=principal_shift(rig, sc.camera)
                )
                seg = np.zeros(seg_raw.shape, np.uint8)
                for b, k in lut.items():
                    seg[seg_raw == b] = k
                write_rgb(root / "rgb" / f"{sc.name}.png", rgb)
                write_depth(root / "depth" / f"{sc.name}.png", depth)
                write_labels(root / "seg" / f"{sc.name}.png", seg)
                views[sc.name] = (rgb, depth)
    finally:
        p.disconnect(physicsClientId=client)

    labels = np.zeros(grid.shape, np.uint8)
    records = []
    for k, ((spec, _), (pos, quat)) in enumerate(zip(placed, poses, strict=True), start=1):
        occ = so.voxelize_object(spec, pos, quat, grid)
        labels[occ & (labels == 0)] = k
        records.append(so.object_record(spec, k, pos, quat))
    write_npz(
        root / "occupancy.npz",
        labels=labels,
        origin=grid.origin.astype(np.float64),
        voxel_size=np.float64(grid.voxel_size),
    )
    meta = {
        "scene": name,
        "frame_id": "world",
        "seed": seed,
        "index": index,
        "workspace": {
            "bounds_min": list(grid.bounds_min),
            "bounds_max": list(grid.bounds_max),
            "voxel_size": grid.voxel_size,
        },
        "depth": {"unit": "mm", "type": "z-depth", "invalid": 0},
        "render": {
            "renderer": "pybullet ER_TINY_RENDERER",
            "near": near,
            "far": far,
            "shadows": bool(shadows),
            "lighting": light.to_dict(),
        },
        "cameras": [camera_record(sc) for sc in cams],
        "objects": records,
    }
    write_json(root / SCENE_FILE, meta)
    if family is not None:  # exact (not rounded): the rig file reproduces this scene's rig
        (root / "rig.json").write_text(json.dumps(rig, indent=1) + "\n")
    if preview:
        from occupancy.sim.preview import contact_sheet

        write_rgb(out / "preview" / f"{name}.png", contact_sheet(views, labels, meta))
    return {
        "scene": name,
        "attempts": attempts,
        "objects_asked": int(rig["physics"]["objects_per_scene"]),
        "objects": [{"type": r["type"], "kind": r["kind"], "textured": r["texture"] is not None} for r in records],
        "occupied_voxels": int((labels > 0).sum()),
    }


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)


def _scene_job(args) -> dict:
    out, index, seed, rig, shadows, preview, family = args
    return generate_scene(Path(out), index, seed, rig, shadows, preview, family)


def generate_dataset(
    out: Path,
    scenes: int,
    seed: int,
    workers: int = 0,
    preview: bool = False,
    shadows: bool = False,
    rig_path=None,
    family_path=None,
) -> dict:
    """Write `scenes` scenes, split.json (2/3 train, 1/3 eval) and dataset.json into `out`.

    rig_path: a rig file (None: the shipped rig.json); family_path: a rig-family file instead, one rig drawn per
    scene (written to the scene's rig.json; dataset.json records the family). workers: processes (0:
    os.cpu_count(); 1: in this process). Returns dataset.json's content, whose `scenes_short_of_objects` lists the
    scenes whose objects kept leaving the box until `max_attempts` ran out. Unusable rig files raise RigError."""
    from tqdm import tqdm

    if rig_path is not None and family_path is not None:
        raise ValueError("give rig_path or family_path, not both")
    out = Path(out)
    family = None
    if family_path is not None:
        from occupancy.sim.family import load_family

        family, rig = load_family(family_path), None
    else:
        rig = load_rig(rig_path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(out, f"cannot make the dataset folder ({e.strerror or e})") from None
    workers = workers or os.cpu_count() or 1
    jobs = [(str(out), i, seed, rig, shadows, preview, family) for i in range(scenes)]
    results: list[dict] = []
    if workers <= 1 or scenes <= 1:
        for job in tqdm(jobs, desc="scenes", unit="scene"):
            results.append(_scene_job(job))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, scenes), initializer=_worker_init, maxtasksperchild=None) as pool:
            for r in tqdm(pool.imap_unordered(_scene_job, jobs), total=scenes, desc="scenes", unit="scene"):
                results.append(r)
    results.sort(key=lambda r: r["scene"])
    names = [r["scene"] for r in results]
    write_json(out / "split.json", split_names(names))
    counts: dict[str, int] = {}
    textured = total = 0
    for r in results:
        for o in r["objects"]:
            counts[o["type"]] = counts.get(o["type"], 0) + 1
            textured += o["textured"]
            total += 1
    summary = {
        "generator": "occupancy.sim.generate",
        "seed": seed,
        "scenes": scenes,
        "shadows": bool(shadows),
        "object_counts": dict(sorted(counts.items())),
        "objects_total": total,
        "textured_share": round(textured / max(total, 1), 4),
        "scenes_short_of_objects": [
            {"scene": r["scene"], "objects": len(r["objects"]), "asked": r["objects_asked"]}
            for r in results
            if len(r["objects"]) < r["objects_asked"]
        ],
    }
    if family is None:
        summary["rig"] = rig
    else:  # every scene's own rig is its rig.json
        summary["rig_family_file"] = str(family_path)
        summary["rig_family"] = family
    write_json(out / "dataset.json", summary)
    return summary

"""A minimal top-down grasp planner for a parallel gripper, using only what the occupancy service returns.

    python clients/examples/grasp_planner.py data/sim/scene_0042 --url http://localhost:8000 [--poses 3] [--out DIR]
    python clients/examples/grasp_planner.py --eval --data data/sim --url http://localhost:8000

Pipeline (see clients/README.md, "Grasp planner"):
 1. create a scene from the eye cameras and ask it for state + visibility + alpha on a 1 cm grid, of one head pose
    (eye_left_07 + eye_right_07) or three (eye_left_00, eye_left_07, eye_left_14);
 2. split the occupied voxels (state == 1) into objects: 26-connected components, dropping tiny ones;
 3. per object, propose top-down grasps: yaw from the principal axes of its (x, y) footprint, closing across the
    minor axis (and across the major one when it fits), opening = width across the closing direction + margins,
    fingertips `grasp_depth` below the top; check the gripper model (two finger boxes + a palm, plus the vertical
    approach corridor above them) against the grid, counting occupied voxels, inferred ones (occupied, seen by no
    view) and unknown ones (255) as obstacles; rank by clearance, fit and how much of the object was seen;
 4. check every grasp that passed against the service's distance field, through the scene handle (the views are
    encoded once for all the queries): the gripper's body as spheres at the grasp and along its vertical approach,
    rejecting grasps with less than `min_clearance` / `min_approach_clearance` (3 mm), each rejection with its
    reason (REJECTIONS);
 5. print the ranked list with the verdicts and save a top-view PNG with the grasps drawn.
`--eval` scores the proposals against the simulator's ground truth (occupancy.npz `labels`): the share of the
planner's collision-free grasps that are collision-free in the GT grid (the same gripper check), and the share whose
centre column lands on the intended object (the GT label under the grasp centre equals the majority GT label under
the object's footprint). The GT code reads occupancy.npz with numpy; the client package does not know about it.

Frames: world frame (x forward, y left, z up, metres, table top at z = 0). Yaw is the angle of the closing
direction from +x, in (-90, 90] degrees. Needs numpy, scipy and opencv-python(-headless) besides the client.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from occupancy_client import STATE_OCCUPIED, STATE_UNKNOWN, Grid, OccupancyClient, Voxels, views_from_scene

CAMERA_SETS = {1: ["eye_left_07", "eye_right_07"], 3: ["eye_left_00", "eye_left_07", "eye_left_14"]}
VOXEL_SIZE = 0.01  # m; the GT grid's resolution
CLEARANCE_CAP = 0.02  # m; clearance beyond this does not raise the score


@dataclass(frozen=True)
class Gripper:
    """A parallel gripper seen from above, approaching vertically (metres).

    Two finger boxes, `finger_thickness` along the closing direction x `finger_width` along the jaw x
    `finger_length` tall, their inner faces `opening` apart; a palm box on top of them, spanning both fingers
    (opening + 2 x finger_thickness) x `palm_width` x `palm_height`. The fingertips stop `grasp_depth` below the
    object's top (never lower than `min_tip_height` above the table). The gripper comes straight down, so the
    columns above the fingers and the palm (up to the grid's top) must be free as well.
    """

    max_opening: float = 0.14  # inner width fully open (Robotiq 2F-140 class)
    finger_thickness: float = 0.012
    finger_width: float = 0.022
    finger_length: float = 0.06
    palm_width: float = 0.04
    palm_height: float = 0.03
    margin: float = 0.01  # free space added on each side of the object when opening
    grasp_depth: float = 0.03
    min_tip_height: float = 0.005
    min_object_voxels: int = 8  # smaller connected components are dropped as noise
    min_clearance: float = 0.003  # m; the distance field must leave this much around the gripper at the grasp ...
    min_approach_clearance: float = 0.003  # ... and at every pose of its vertical approach
    approach_height: float = 0.12  # m above the grasp where the approach starts (capped at the grid's top)
    approach_step: float = 0.01  # m between the approach poses checked


@dataclass
class Grasp:
    """One top-down grasp. (x, y): centre between the fingers; z: fingertip height; yaw: closing direction."""

    object_id: int
    x: float
    y: float
    z: float
    yaw_deg: float
    opening: float
    object_top: float
    collision_free: bool = False
    clearance: float = 0.0
    score: float = 0.0
    object_voxels: int = 0
    visible_fraction: float = 0.0
    axis: str = "minor"
    grasp_clearance: float | None = None  # m, the distance field's clearance of the gripper's spheres at the grasp
    approach_clearance: float | None = None  # m, the smallest along the approach (None: not checked)
    rejected: str | None = None  # why the grasp is not offered (REJECTIONS); None: accepted

    @property
    def accepted(self) -> bool:
        return self.rejected is None


# why a proposal is not offered; `plan` counts each in its report
REJECTIONS = {
    "voxel_collision": "the gripper or its approach corridor touches an occupied, inferred or unknown voxel",
    "grasp_clearance": "the distance field leaves less than min_clearance around the gripper at the grasp",
    "approach_clearance": "the distance field leaves less than min_approach_clearance on the way down",
}


@dataclass(frozen=True)
class Box:
    """A box standing upright: centre (cx, cy), half extents along the closing direction u / the jaw v, z range."""

    cx: float
    cy: float
    half_u: float
    half_v: float
    z0: float
    z1: float
    yaw: float  # rad, direction of u from +x


# ---------------------------------------------------------------- geometry of the gripper


def gripper_boxes(g: Grasp, gripper: Gripper, z_top: float) -> list[Box]:
    """Finger, finger, palm, each extended up to `z_top` (the vertical approach corridor)."""
    yaw = math.radians(g.yaw_deg)
    u = np.array([math.cos(yaw), math.sin(yaw)])
    off = g.opening / 2 + gripper.finger_thickness / 2
    palm_bottom = g.z + gripper.finger_length
    top = max(z_top, palm_bottom + gripper.palm_height)
    boxes = []
    for side in (-1.0, 1.0):
        c = np.array([g.x, g.y]) + side * off * u
        boxes.append(
            Box(float(c[0]), float(c[1]), gripper.finger_thickness / 2, gripper.finger_width / 2, g.z, top, yaw)
        )
    boxes.append(Box(g.x, g.y, g.opening / 2 + gripper.finger_thickness, gripper.palm_width / 2, palm_bottom, top, yaw))
    return boxes


def box_voxels(box: Box, grid: Grid) -> np.ndarray:
    """Indices (N, 3) of the grid voxels the box touches: voxel centres inside the box grown by half a voxel
    (a conservative overlap test). Parts of the box outside the grid are ignored."""
    h = grid.voxel_size / 2
    cu, su = math.cos(box.yaw), math.sin(box.yaw)
    ex = abs(box.half_u * cu) + abs(box.half_v * su) + h
    ey = abs(box.half_u * su) + abs(box.half_v * cu) + h
    lo = np.array([box.cx - ex, box.cy - ey, box.z0 - h])
    hi = np.array([box.cx + ex, box.cy + ey, box.z1 + h])
    i0 = np.maximum(np.floor((lo - grid.bounds_min) / grid.voxel_size).astype(int), 0)
    i1 = np.minimum(np.ceil((hi - grid.bounds_min) / grid.voxel_size).astype(int), np.asarray(grid.shape))
    if np.any(i1 <= i0):
        return np.zeros((0, 3), np.int64)
    idx = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(i0, i1, strict=True)], indexing="ij"), -1)
    idx = idx.reshape(-1, 3)
    p = grid.index_to_world(idx)
    d = p[:, :2] - (box.cx, box.cy)
    du = d[:, 0] * cu + d[:, 1] * su
    dv = -d[:, 0] * su + d[:, 1] * cu
    inside = (np.abs(du) <= box.half_u + h) & (np.abs(dv) <= box.half_v + h)
    inside &= (p[:, 2] >= box.z0 - h) & (p[:, 2] <= box.z1 + h)
    return idx[inside]


def gripper_voxels(g: Grasp, gripper: Gripper, grid: Grid) -> np.ndarray:
    z_top = float(grid.bounds_max[2])
    parts = [box_voxels(b, grid) for b in gripper_boxes(g, gripper, z_top)]
    return np.unique(np.concatenate(parts), axis=0) if parts else np.zeros((0, 3), np.int64)


def check_grasp(g: Grasp, gripper: Gripper, grid: Grid, clearance_map: np.ndarray) -> tuple[bool, float]:
    """(collision_free, clearance in m): clearance is the smallest distance from a gripper voxel to an obstacle
    voxel (centre to centre), 0 when the gripper overlaps one. `clearance_map` = `clearance_field(obstacles)`."""
    idx = gripper_voxels(g, gripper, grid)
    if len(idx) == 0:
        return True, 1.0
    c = min(float(clearance_map[idx[:, 0], idx[:, 1], idx[:, 2]].min()), 1.0)  # 1 m: no obstacle anywhere near
    return c > 0, c


def clearance_field(obstacles: np.ndarray, voxel_size: float) -> np.ndarray:
    """Distance (m) from every voxel centre to the nearest obstacle voxel centre (0 on obstacles)."""
    if not obstacles.any():
        return np.full(obstacles.shape, np.inf)
    return ndimage.distance_transform_edt(~obstacles) * voxel_size


def obstacles_of(grid: Grid) -> np.ndarray:
    """What the gripper must not touch: every occupied voxel (observed or inferred) and every unknown one."""
    obstacles = grid.state == STATE_OCCUPIED
    obstacles |= grid.state == STATE_UNKNOWN
    return obstacles


# ---------------------------------------------------------------- segmentation and proposals


def segment(occupied: np.ndarray, min_voxels: int) -> tuple[np.ndarray, list[int]]:
    """26-connected components of `occupied`; returns labels (0 background) and the ids kept (>= min_voxels)."""
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), bool))
    sizes = np.bincount(labels.reshape(-1), minlength=n + 1)
    keep = [k for k in range(1, n + 1) if sizes[k] >= min_voxels]
    labels[~np.isin(labels, keep)] = 0
    return labels, keep


def _axis_grasps(
    obj_id: int,
    xy: np.ndarray,
    top: np.ndarray,
    close: np.ndarray,
    jaw: np.ndarray,
    positions: list[float],
    axis: str,
    gripper: Gripper,
    voxel: float,
) -> list[Grasp]:
    """Grasps closing along `close` at jaw positions `positions` (m along `jaw` from the footprint centre)."""
    out = []
    centre = xy.mean(0)
    pu, pv = (xy - centre) @ close, (xy - centre) @ jaw
    yaw = math.degrees(math.atan2(close[1], close[0]))
    yaw = yaw - 180.0 if yaw > 90.0 else (yaw + 180.0 if yaw <= -90.0 else yaw)
    for pos in positions:
        slab = np.abs(pv - pos) <= gripper.finger_width / 2 + voxel / 2
        if not slab.any():
            continue
        lo_u, hi_u = pu[slab].min() - voxel / 2, pu[slab].max() + voxel / 2
        opening = (hi_u - lo_u) + 2 * gripper.margin
        if opening > gripper.max_opening:
            continue
        c = centre + close * (lo_u + hi_u) / 2 + jaw * pos
        obj_top = float(top[slab].max())
        z = max(obj_top - gripper.grasp_depth, gripper.min_tip_height)
        out.append(Grasp(obj_id, float(c[0]), float(c[1]), float(z), yaw, float(opening), obj_top, axis=axis))
    return out


def propose(obj_mask: np.ndarray, obj_id: int, grid: Grid, gripper: Gripper) -> list[Grasp]:
    """Top-down grasp candidates for one object (a boolean voxel mask)."""
    cols = np.argwhere(obj_mask.any(axis=2))  # footprint columns (ix, iy)
    if len(cols) == 0:
        return []
    xy = grid.index_to_world(np.c_[cols, np.zeros(len(cols))])[:, :2]
    k_top = obj_mask.shape[2] - 1 - np.argmax(obj_mask[cols[:, 0], cols[:, 1], ::-1], axis=1)
    top = grid.bounds_min[2] + (k_top + 1) * grid.voxel_size  # top face of each column's highest voxel
    if len(xy) >= 2:
        _, evecs = np.linalg.eigh(np.cov((xy - xy.mean(0)).T) + 1e-12 * np.eye(2))
        minor, major = evecs[:, 0], evecs[:, 1]
    else:
        minor, major = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    along = (xy - xy.mean(0)) @ major
    extent = along.max() - along.min() + grid.voxel_size
    positions = [float((along.max() + along.min()) / 2)]
    if extent > 3 * gripper.finger_width:  # elongated: also try nearer each end
        positions += [positions[0] - extent / 4, positions[0] + extent / 4]
    out = _axis_grasps(obj_id, xy, top, minor, major, positions, "minor", gripper, grid.voxel_size)
    # closing along the major axis, at the centre, when the object is small enough that way too
    across = (xy - xy.mean(0)) @ minor
    out += _axis_grasps(
        obj_id, xy, top, major, minor, [float((across.max() + across.min()) / 2)], "major", gripper, grid.voxel_size
    )
    return out


def plan(grid: Grid, gripper: Gripper | None = None, field=None) -> tuple[list[Grasp], np.ndarray]:
    """Ranked grasps over every object of `grid` (needs state; visibility optional) and the object labels.

    `field`: a `ClearanceField` (the service's distance field through a scene handle, or a local one); each grasp
    that passes the voxel check is then checked against it at the grasp and along its approach. Every grasp not
    offered carries the reason (`Grasp.rejected`, one of REJECTIONS)."""
    gripper = gripper or Gripper()
    if grid.state is None:
        raise ValueError("the planner needs the state_u8 grid")
    labels, ids = segment(grid.state == STATE_OCCUPIED, gripper.min_object_voxels)
    clearance = clearance_field(obstacles_of(grid), grid.voxel_size)
    seen = grid.visibility > 0 if grid.visibility is not None else np.ones(grid.shape, bool)
    grasps = []
    for k in ids:
        mask = labels == k
        n = int(mask.sum())
        visible = float(seen[mask].mean())
        for g in propose(mask, k, grid, gripper):
            g.collision_free, g.clearance = check_grasp(g, gripper, grid, clearance)
            g.object_voxels, g.visible_fraction = n, visible
            if not g.collision_free:
                g.rejected = "voxel_collision"
            grasps.append(g)
    if field is not None:
        check_clearances([g for g in grasps if g.accepted], gripper, grid, field)
    for g in grasps:
        fit = 1.0 - g.opening / gripper.max_opening
        g.score = (
            0.5 * min(g.clearance, CLEARANCE_CAP) / CLEARANCE_CAP + 0.2 * fit + 0.3 * g.visible_fraction
            if g.accepted
            else 0.0
        )
    grasps.sort(key=lambda g: (not g.accepted, not g.collision_free, -g.score, -g.clearance))
    return grasps, labels


def rejection_counts(grasps: list[Grasp]) -> dict[str, int]:
    """How many proposals were accepted and how many were rejected for each reason."""
    out = {"accepted": sum(g.accepted for g in grasps), **dict.fromkeys(REJECTIONS, 0)}
    for g in grasps:
        if g.rejected is not None:
            out[g.rejected] += 1
    return out


# ---------------------------------------------------------------- the distance field: clearance of spheres


def box_spheres(box: Box) -> np.ndarray:
    """(S, 4) spheres x, y, z, r inside an upright box: radius half its smallest side, centres on a lattice inset by
    the radius, at most a radius apart (as cuRobo approximates links)."""
    r = min(box.half_u, box.half_v, (box.z1 - box.z0) / 2)

    def axis(half: float) -> np.ndarray:
        n = max(int(math.ceil(2 * max(half - r, 0.0) / r)) + 1, 1)
        return np.linspace(-(half - r), half - r, n)

    cu, su = math.cos(box.yaw), math.sin(box.yaw)
    u, v, z = np.meshgrid(axis(box.half_u), axis(box.half_v), (box.z0 + box.z1) / 2 + axis((box.z1 - box.z0) / 2))
    x = box.cx + u * cu - v * su
    y = box.cy + u * su + v * cu
    return np.stack([x.ravel(), y.ravel(), z.ravel(), np.full(x.size, r)], axis=1)


def gripper_spheres(g: Grasp, gripper: Gripper, lift: float = 0.0) -> np.ndarray:
    """The gripper's body (two fingers and the palm, at their real heights) as spheres, `lift` m above the grasp."""
    moved = replace(g, z=g.z + lift)
    top = moved.z + gripper.finger_length + gripper.palm_height
    return np.concatenate([box_spheres(replace(b, z1=min(b.z1, top))) for b in gripper_boxes(moved, gripper, 0.0)])


def approach_lifts(g: Grasp, gripper: Gripper, grid: Grid) -> np.ndarray:
    """Heights above the grasp of the approach poses checked: every approach_step from the start down (the grasp
    itself, lift 0, is checked on its own)."""
    room = float(grid.bounds_max[2]) - (g.z + gripper.finger_length + gripper.palm_height)
    top = max(min(gripper.approach_height, room), 0.0)
    n = int(math.floor(top / gripper.approach_step + 1e-9))
    return gripper.approach_step * np.arange(1, n + 1)


class ClearanceField:
    """Sphere clearances (m, distance at the centre minus the radius) from the service's distance field, asked of
    a cached scene (`SceneHandle.query(collision=...)`), in batches of at most `max_spheres`."""

    def __init__(self, scene, max_spheres: int = 10_000, voxel_size: float = VOXEL_SIZE, max_distance: float = 0.2):
        self.scene, self.max_spheres = scene, max_spheres
        self.voxel_size, self.max_distance = voxel_size, max_distance
        self.queries = 0

    def __call__(self, spheres: np.ndarray) -> np.ndarray:
        from occupancy_client import Collision

        out = []
        for s in range(0, len(spheres), self.max_spheres):
            chunk = spheres[s : s + self.max_spheres]
            spec = Collision.from_array(chunk, voxel_size=self.voxel_size, max_distance=self.max_distance)
            out.append(np.asarray(self.scene.query(collision=spec).collision.clearance, np.float64))
            self.queries += 1
        return np.concatenate(out) if out else np.zeros(0)


class LocalClearanceField:
    """The same clearances from a state grid on this machine (unknown voxels occupied, as the service's default):
    distance from each centre to the nearest obstacle voxel's cube, minus the radius. For planning on ground truth."""

    def __init__(self, grid: Grid):
        self.grid = grid
        self.dist = clearance_field(obstacles_of(grid), grid.voxel_size)
        self.queries = 0

    def __call__(self, spheres: np.ndarray) -> np.ndarray:
        self.queries += 1
        idx, inside = self.grid.world_to_index(spheres[:, :3])
        d = np.full(len(spheres), 1.0)
        d[inside] = self.dist[idx[inside, 0], idx[inside, 1], idx[inside, 2]] - self.grid.voxel_size / 2
        return np.minimum(d, 1.0) - spheres[:, 3]


def check_clearances(grasps: list[Grasp], gripper: Gripper, grid: Grid, field) -> None:
    """Set each grasp's grasp_clearance and approach_clearance from `field` (spheres (S, 4) -> clearances (S,)),
    asked once for all of them; reject those below the gripper's stated minimums."""
    parts, owners = [], []
    for i, g in enumerate(grasps):
        for j, lift in enumerate([0.0, *approach_lifts(g, gripper, grid)]):
            sph = gripper_spheres(g, gripper, lift)
            parts.append(sph)
            owners.append(np.full((len(sph), 2), (i, j)))
    if not parts:
        return
    clearance = field(np.concatenate(parts))
    owner = np.concatenate(owners)
    for i, g in enumerate(grasps):
        mine = owner[:, 0] == i
        at_grasp = mine & (owner[:, 1] == 0)
        on_way = mine & (owner[:, 1] > 0)
        g.grasp_clearance = float(clearance[at_grasp].min())
        g.approach_clearance = float(clearance[on_way].min()) if on_way.any() else None
        if g.grasp_clearance < gripper.min_clearance:
            g.rejected = "grasp_clearance"
        elif g.approach_clearance is not None and g.approach_clearance < gripper.min_approach_clearance:
            g.rejected = "approach_clearance"


# ---------------------------------------------------------------- output


def format_grasps(grasps: list[Grasp]) -> str:
    lines = [" #  obj      x      y      z    yaw  open  clear  free  seen  score  field  verdict"]
    for i, g in enumerate(grasps):
        field = "   -  " if g.grasp_clearance is None else f"{1000 * g.grasp_clearance:4.0f}mm"
        lines.append(
            f"{i + 1:2d} {g.object_id:4d} {g.x:+.3f} {g.y:+.3f} {g.z:.3f} {g.yaw_deg:+6.1f} "
            f"{1000 * g.opening:4.0f}mm {1000 * min(g.clearance, 1):4.0f}mm {'yes' if g.collision_free else ' no'}"
            f"  {g.visible_fraction:4.2f}  {g.score:.3f} {field}  {g.rejected or 'accepted'}"
        )
    if not grasps:
        lines.append("    (no objects found, no grasps)")
    counts = rejection_counts(grasps)
    lines.append(", ".join(f"{k}: {v}" for k, v in counts.items()))
    return "\n".join(lines)


def draw_top_view(
    grid: Grid, labels: np.ndarray, grasps: list[Grasp], gripper: Gripper, path: Path, scale: int = 8
) -> np.ndarray:
    """Top view (x forward = up, y left = left, robot at the bottom): height of occupied voxels in colour, inferred
    ones (seen by no view) hatched, free columns with unknown voxels grey, object outlines with their ids; grasps
    as finger rectangles (green: collision-free)."""
    nx, ny, _ = grid.shape
    occ = grid.state == STATE_OCCUPIED
    k_top = np.where(occ.any(2), occ.shape[2] - 1 - np.argmax(occ[:, :, ::-1], axis=2), -1)
    height = (k_top + 1) * grid.voxel_size
    img = np.full((nx, ny, 3), 255, np.uint8)
    unknown_col = (grid.state == STATE_UNKNOWN).any(2)  # the vertical approach through such a column is blocked
    img[unknown_col] = (150, 150, 150)
    has = k_top >= 0
    if has.any():
        norm = np.clip(height / max(float(height.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
        colour = cv2.applyColorMap(norm.reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(nx, ny, 3)
        img[has] = colour[has]
    img = img[::-1, ::-1]  # rows: +x up; columns: +y to the left
    img = cv2.resize(img, (ny * scale, nx * scale), interpolation=cv2.INTER_NEAREST)
    if grid.visibility is not None:  # hatch columns whose top voxel nobody saw
        vis_top = np.take_along_axis(grid.visibility, np.maximum(k_top, 0)[..., None], 2)[..., 0]
        inferred = (has & (vis_top == 0))[::-1, ::-1]
        ys, xs = np.nonzero(inferred)
        for r, c in zip(ys, xs, strict=True):
            cv2.line(img, (c * scale, r * scale + scale - 1), (c * scale + scale - 1, r * scale), (0, 0, 255), 1)

    for k in np.unique(labels[labels > 0]):  # outline each object's footprint, with its id
        foot = np.ascontiguousarray((labels == k).any(2)[::-1, ::-1]).astype(np.uint8)
        foot = cv2.resize(foot, (ny * scale, nx * scale), interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(foot, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, (40, 40, 40), 1)
        r, c = np.argwhere(foot).min(0)
        cv2.putText(img, f"obj {k}", (int(c), max(int(r) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (40, 40, 40), 1)

    def px(x, y):
        col = (ny - (y - grid.bounds_min[1]) / grid.voxel_size) * scale
        row = (nx - (x - grid.bounds_min[0]) / grid.voxel_size) * scale
        return col, row

    for rank, g in reversed(list(enumerate(grasps))):
        colour = (0, 170, 0) if g.collision_free else (0, 0, 220)
        for b in gripper_boxes(g, gripper, g.z)[:2]:
            cu, su = math.cos(b.yaw), math.sin(b.yaw)
            corners = [
                (b.cx + a * b.half_u * cu - c * b.half_v * su, b.cy + a * b.half_u * su + c * b.half_v * cu)
                for a, c in ((-1, -1), (1, -1), (1, 1), (-1, 1))
            ]
            pts = np.array([px(*p) for p in corners], np.float32).round().astype(np.int32)
            cv2.polylines(img, [pts], True, colour, 2)
        c0 = px(g.x, g.y)
        cv2.circle(img, (round(c0[0]), round(c0[1])), 3, colour, -1)
        cv2.putText(
            img,
            str(rank + 1),
            (round(c0[0]) + 4, round(c0[1]) - 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    legend = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(
        legend,
        "top view, +x up, +y left | colour: height | red hatch: inferred | grey: unknown above | green: collision-free",
        (4, 15),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.33,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    out = np.vstack([img, legend])
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), out):
        raise OSError(f"cannot write {path}")
    return out


# ---------------------------------------------------------------- the service call


GRID_VOXELS = Voxels(encoding=("state_u8", "visibility_u8", "alpha_f16"), voxel_size=VOXEL_SIZE)


def request_grid(client: OccupancyClient, scene: Path, poses: int, voxel_size: float = VOXEL_SIZE) -> Grid:
    """One stateless POST /occupancy: the grid only (no distance-field checks)."""
    views = views_from_scene(scene, CAMERA_SETS[poses])
    result = client.occupancy(views, voxels=replace(GRID_VOXELS, voxel_size=voxel_size))
    return result.grid


def plan_scene(client: OccupancyClient, scene: Path, poses: int, gripper: Gripper) -> tuple[Grid, list, np.ndarray]:
    """Encode the views once (a scene handle), ask it for the grid, then for the distance-field clearances of
    every candidate grasp and its approach (one collision query per max_spheres spheres); delete the scene."""
    views = views_from_scene(scene, CAMERA_SETS[poses])
    max_spheres = int(client.model().limits.get("max_spheres", 10_000))
    with client.create_scene(views) as handle:
        grid = handle.query(voxels=GRID_VOXELS).grid
        field = ClearanceField(handle, max_spheres)
        grasps, labels = plan(grid, gripper, field)
    return grid, grasps, labels


# ---------------------------------------------------------------- evaluation against simulator ground truth


def load_gt(scene: Path) -> Grid:
    """occupancy.npz of a sim scene as a Grid whose `state` holds the GT object labels (0 free, k object k)."""
    with np.load(scene / "occupancy.npz") as z:
        labels, origin, size = z["labels"], z["origin"], float(z["voxel_size"])
    return Grid(np.asarray(origin, float), size, tuple(labels.shape), state=labels.astype(np.uint8))


def resample_labels(gt: Grid, grid: Grid) -> np.ndarray:
    """GT labels at the centres of `grid`'s voxels (nearest GT voxel; 0 outside the GT grid)."""
    idx, inside = gt.world_to_index(grid.centers().reshape(-1, 3))
    out = np.zeros(len(idx), np.uint8)
    out[inside] = gt.state[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
    return out.reshape(grid.shape)


def top_labels(labels: np.ndarray) -> np.ndarray:
    """(nx, ny): the label of the highest non-zero voxel of each column (0 for an empty column)."""
    nz = labels.shape[2]
    k = nz - 1 - np.argmax(labels[:, :, ::-1] > 0, axis=2)
    top = np.take_along_axis(labels, k[..., None], 2)[..., 0]
    return np.where((labels > 0).any(2), top, 0)


def evaluate(grasps: list[Grasp], objects: np.ndarray, grid: Grid, gt_labels: np.ndarray, gripper: Gripper) -> dict:
    """Per grasp: collision-free in the GT grid (same gripper check), and whether its centre column's GT label is
    the majority GT label under its object's footprint. `gt_labels` on `grid`'s geometry."""
    gt_clear = clearance_field(gt_labels > 0, grid.voxel_size)
    cols = top_labels(gt_labels)
    intended = {}
    for k in {g.object_id for g in grasps}:
        under = cols[(objects == k).any(2)]
        under = under[under > 0]
        intended[k] = int(np.bincount(under).argmax()) if len(under) else 0
    rows = []
    for g in grasps:
        free, _ = check_grasp(g, gripper, grid, gt_clear)
        idx, inside = grid.world_to_index([[g.x, g.y, g.z]])
        centre_label = int(cols[idx[0, 0], idx[0, 1]]) if inside[0] else 0
        rows.append(
            {
                "collision_free_gt": bool(free),
                "on_object": bool(intended[g.object_id] > 0 and centre_label == intended[g.object_id]),
            }
        )
    return {"rows": rows}


def _share(rows: list[dict], key: str) -> float | None:
    return sum(r[key] for r in rows) / len(rows) if rows else None


def _fmt(x: float | None, n: int) -> str:
    return f"n/a (0 of {n})" if x is None else f"{100 * x:5.1f}% of {n}"


def run_eval(
    client: OccupancyClient | None,
    data: Path,
    poses_list: list[int],
    gripper: Gripper,
    source: str = "service",
    limit: int | None = None,
) -> dict:
    """Over the eval split: GT collision-free share and on-object share of the planner's collision-free grasps
    (and of all its proposals), for each number of head poses."""
    names = json.loads((data / "split.json").read_text())["eval"][:limit]
    report = {}
    for poses in poses_list:
        feasible_rows, all_rows, top_rows, n_objects, t0 = [], [], [], 0, time.perf_counter()
        rejections: dict[str, int] = {}
        for name in names:
            scene = data / name
            gt = load_gt(scene)
            if source == "gt":  # a pipeline check: plan on the ground truth itself (everything seen)
                grid = replace(gt, state=(gt.state > 0).astype(np.uint8), visibility=np.ones(gt.shape, np.uint8))
                grasps, objects = plan(grid, gripper, LocalClearanceField(grid))
            else:
                grid, grasps, objects = plan_scene(client, scene, poses, gripper)
            for k, v in rejection_counts(grasps).items():
                rejections[k] = rejections.get(k, 0) + v
            n_objects += len({g.object_id for g in grasps})
            rows = evaluate(grasps, objects, grid, resample_labels(gt, grid), gripper)["rows"]
            all_rows += rows
            feasible_rows += [r for g, r in zip(grasps, rows, strict=True) if g.accepted]
            best = {}
            for g, r in zip(grasps, rows, strict=True):  # the top-ranked accepted grasp of each object
                if g.accepted and g.object_id not in best:
                    best[g.object_id] = r
            top_rows += list(best.values())
        report[poses] = {
            "scenes": len(names),
            "objects": n_objects,
            "proposals": len(all_rows),
            "feasible": len(feasible_rows),
            "rejections": rejections,
            "gt_collision_free": _share(feasible_rows, "collision_free_gt"),
            "on_object": _share(feasible_rows, "on_object"),
            "gt_collision_free_all": _share(all_rows, "collision_free_gt"),
            "on_object_all": _share(all_rows, "on_object"),
            "top1_gt_collision_free": _share(top_rows, "collision_free_gt"),
            "top1_on_object": _share(top_rows, "on_object"),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        r = report[poses]
        print(
            f"{poses} head pose(s), {r['scenes']} scenes, {r['objects']} objects, {r['proposals']} proposals, "
            f"{r['feasible']} accepted by the planner (rejected: "
            + ", ".join(f"{k} {v}" for k, v in rejections.items() if k != "accepted")
            + "):"
        )
        print(
            f"  GT collision-free: {_fmt(r['gt_collision_free'], r['feasible'])} planner-feasible grasps "
            f"(all proposals: {_fmt(r['gt_collision_free_all'], r['proposals'])}; best per object: "
            f"{_fmt(r['top1_gt_collision_free'], len(top_rows))})"
        )
        print(
            f"  on the intended object: {_fmt(r['on_object'], r['feasible'])} planner-feasible grasps "
            f"(all proposals: {_fmt(r['on_object_all'], r['proposals'])}; best per object: "
            f"{_fmt(r['top1_on_object'], len(top_rows))})"
        )
    return report


# ---------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="?", help="scene folder (not with --eval)")
    p.add_argument("--url", default="http://localhost:8000")
    p.add_argument("--api-key", default=None)
    p.add_argument(
        "--poses",
        type=int,
        choices=sorted(CAMERA_SETS),
        default=1,
        help="1: eye_left_07 + eye_right_07; 3: eye_left_00, _07, _14",
    )
    p.add_argument("--out", default="grasps", help="folder for grasps.json and topview.png")
    p.add_argument("--eval", action="store_true", help="score against GT over the eval split, 1 and 3 head poses")
    p.add_argument("--data", default="data/sim", help="dataset folder with split.json (for --eval)")
    p.add_argument("--limit", type=int, default=None, help="--eval: only the first N eval scenes")
    p.add_argument(
        "--source",
        choices=["service", "gt"],
        default="service",
        help="--eval: plan on the service's grid, or on the GT grid itself (a pipeline check)",
    )
    p.add_argument("--json", default=None, help="--eval: also write the figures to this JSON file")
    args = p.parse_args(argv)
    gripper = Gripper()
    with OccupancyClient(args.url, api_key=args.api_key, timeout=300.0) as client:
        if args.eval:
            report = run_eval(
                client if args.source == "service" else None, Path(args.data), [1, 3], gripper, args.source, args.limit
            )
            if args.json:
                Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
            return 0
        if not args.scene:
            p.error("give a scene folder, or --eval")
        grid, grasps, _labels = plan_scene(client, Path(args.scene), args.poses, gripper)
    print(format_grasps(grasps))
    out = Path(args.out)
    draw_top_view(grid, _labels, grasps, gripper, out / "topview.png")
    (out / "grasps.json").write_text(
        json.dumps(
            {
                "gripper": asdict(gripper),
                "grid": {"origin": grid.bounds_min.tolist(), "voxel_size": grid.voxel_size, "shape": list(grid.shape)},
                "rejections": rejection_counts(grasps),
                "grasps": [asdict(g) for g in grasps],
            },
            indent=1,
        )
        + "\n"
    )
    print(f"wrote {out / 'topview.png'} and {out / 'grasps.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

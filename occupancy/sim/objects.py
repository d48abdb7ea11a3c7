"""The simulated object set: YCB-sized procedural primitives and pybullet_data meshes, procedural textures,
OBJ files with UVs (the visual mesh is the mesh we voxelise) and ground-truth voxelisation.

An object is described by an `ObjectSpec` drawn with `sample_object(rng)`. Its body frame is the frame of its
visual mesh: primitives are centred at their centre (cylinders along z), meshes are normalised so that their
bounding-box centre is the origin and their largest extent is 1, then scaled uniformly by `spec.scale` (m).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from occupancy.data import write_rgb
from occupancy.grid import WorkspaceGrid
from occupancy.sim.surface_voxels import surface_voxels

# name -> (kind, weight). Primitives sum to 0.7, meshes to 0.3.
OBJECT_TYPES: dict[str, tuple[str, float]] = {
    "cracker_box": ("box", 0.10),
    "sugar_box": ("box", 0.10),
    "block": ("box", 0.15),
    "can": ("cylinder", 0.12),
    "bottle": ("cylinder", 0.08),
    "ball": ("sphere", 0.15),
    "mug": ("mesh", 0.07),
    "duck": ("mesh", 0.04),
    "teddy": ("mesh", 0.04),
    "lego": ("mesh", 0.04),
    "bunny": ("mesh", 0.03),
    "soccerball": ("mesh", 0.03),
    "blob": ("mesh", 0.05),
}

# Mesh assets under pybullet_data: file (blob: a random_urdfs/NNN/NNN.obj) and the range of the largest extent (m).
MESH_ASSETS: dict[str, tuple[str, tuple[float, float]]] = {
    "mug": ("objects/mug.obj", (0.11, 0.13)),
    "duck": ("duck.obj", (0.08, 0.12)),
    "teddy": ("teddy2_VHACD_CHs.obj", (0.10, 0.15)),
    "lego": ("lego/lego.obj", (0.06, 0.09)),
    "bunny": ("bunny.obj", (0.08, 0.12)),
    "soccerball": ("soccerball.obj", (0.07, 0.10)),
    "blob": ("random_urdfs/{index:03d}/{index:03d}.obj", (0.08, 0.12)),
}
NUM_BLOBS = 1000
TEXTURES = ("stripes", "checker", "noise", "label")
TEXTURED_PROB = 0.8
TEXTURE_PX = 128
DENSITY = 400.0  # kg / m^3, for masses only
MESH_VOXELS_PER_EXTENT = 96  # fine voxelisation of normalised meshes: pitch = 1 / this (of the largest extent)


@dataclass
class ObjectSpec:
    """One object instance. size: box {"x","y","z"} full extents, cylinder {"radius","height"},
    sphere {"radius"}, mesh {"extent"} (largest extent, = scale). Colours are RGB in [0, 1]."""

    type: str
    kind: str
    size: dict[str, float]
    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    texture: str | None
    texture_seed: int
    scale: float = 1.0
    mesh_file: str | None = None  # relative to pybullet_data for meshes

    @property
    def bounding_radius(self) -> float:
        if self.kind == "box":
            return 0.5 * float(np.linalg.norm([self.size["x"], self.size["y"], self.size["z"]]))
        if self.kind == "cylinder":
            return float(np.hypot(self.size["radius"], 0.5 * self.size["height"]))
        if self.kind == "sphere":
            return self.size["radius"]
        return 0.5 * float(np.linalg.norm(mesh_asset(self.mesh_file).extents)) * self.scale

    @property
    def volume(self) -> float:
        s = self.size
        if self.kind == "box":
            return s["x"] * s["y"] * s["z"]
        if self.kind == "cylinder":
            return np.pi * s["radius"] ** 2 * s["height"]
        if self.kind == "sphere":
            return 4 / 3 * np.pi * s["radius"] ** 3
        return float(np.prod(mesh_asset(self.mesh_file).extents)) * self.scale**3 * 0.5


def pybullet_data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


# Shapes the fixed rig never draws: only a rig with an "objects" section (a rig family's scenes) can name them.
# pybullet_data's domino, stone (a flat slab) and duck_vhacd (the convex-decomposed duck), and primitives with other
# proportions: plates, discs, rods, pillars, small cubes (pybullet's cube_small) and marbles.
EXTRA_OBJECT_TYPES: dict[str, tuple[str, float]] = {
    "plate": ("box", 0.06),
    "small_cube": ("box", 0.06),
    "pillar": ("box", 0.05),
    "disc": ("cylinder", 0.05),
    "rod": ("cylinder", 0.05),
    "marble": ("sphere", 0.04),
    "domino": ("mesh", 0.04),
    "stone": ("mesh", 0.04),
    "duck_vhacd": ("mesh", 0.03),
}
MESH_ASSETS.update(
    {
        "domino": ("domino/domino.obj", (0.05, 0.09)),
        "stone": ("stone.obj", (0.07, 0.12)),
        "duck_vhacd": ("duck_vhacd.obj", (0.07, 0.11)),
    }
)
ALL_OBJECT_TYPES: dict[str, tuple[str, float]] = {**OBJECT_TYPES, **EXTRA_OBJECT_TYPES}


@dataclass(frozen=True)
class ObjectDraw:
    """A rig's "objects" section: type weights (names of ALL_OBJECT_TYPES) and a uniform size factor range."""

    types: tuple[tuple[str, float], ...]
    scale: tuple[float, float]

    @classmethod
    def from_rig(cls, rig: dict) -> ObjectDraw | None:
        """None for a rig without an "objects" section (the fixed rig: sample_object's own draw)."""
        o = rig.get("objects")
        if o is None:
            return None
        return cls(
            tuple((str(k), float(v)) for k, v in o["types"].items()), (float(o["scale"][0]), float(o["scale"][1]))
        )


def _random_color(rng: np.random.Generator) -> tuple[float, float, float]:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(80, 255), rng.uniform(70, 255)]]], dtype=np.float32)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return tuple(float(round(c, 4)) for c in rgb)


def _draw_size(name: str, rng: np.random.Generator) -> tuple[dict[str, float], float, str | None]:
    """(size, scale, mesh_file) of object type `name`, before rounding."""
    jitter = lambda: float(rng.uniform(0.9, 1.1))  # noqa: E731
    mesh_file = None
    scale = 1.0
    if name == "cracker_box":
        size = {"x": 0.16 * jitter(), "y": 0.06 * jitter(), "z": 0.21 * jitter()}
    elif name == "sugar_box":
        size = {"x": 0.09 * jitter(), "y": 0.045 * jitter(), "z": 0.175 * jitter()}
    elif name == "block":
        size = {k: float(rng.uniform(0.03, 0.08)) for k in ("x", "y", "z")}
    elif name == "can":
        size = {"radius": float(rng.uniform(0.03, 0.036)), "height": float(rng.uniform(0.09, 0.12))}
    elif name == "bottle":
        size = {"radius": float(rng.uniform(0.03, 0.04)), "height": float(rng.uniform(0.15, 0.2))}
    elif name == "ball":
        size = {"radius": float(rng.uniform(0.03, 0.06))}
    elif name == "plate":
        size = {
            "x": float(rng.uniform(0.1, 0.18)),
            "y": float(rng.uniform(0.08, 0.15)),
            "z": float(rng.uniform(0.008, 0.02)),
        }
    elif name == "small_cube":
        size = dict.fromkeys(("x", "y", "z"), float(rng.uniform(0.02, 0.04)))
    elif name == "pillar":
        size = {
            "x": float(rng.uniform(0.03, 0.05)),
            "y": float(rng.uniform(0.03, 0.05)),
            "z": float(rng.uniform(0.14, 0.22)),
        }
    elif name == "disc":
        size = {"radius": float(rng.uniform(0.035, 0.07)), "height": float(rng.uniform(0.008, 0.02))}
    elif name == "rod":
        size = {"radius": float(rng.uniform(0.007, 0.015)), "height": float(rng.uniform(0.12, 0.22))}
    elif name == "marble":
        size = {"radius": float(rng.uniform(0.012, 0.025))}
    else:
        pattern, (lo, hi) = MESH_ASSETS[name]
        mesh_file = pattern.format(index=int(rng.integers(NUM_BLOBS))) if name == "blob" else pattern
        scale = float(rng.uniform(lo, hi))
        size = {"extent": scale}
    return size, scale, mesh_file


def sample_object(rng: np.random.Generator, draw: ObjectDraw | None = None) -> ObjectSpec:
    """Draw an object type, its size, colours and texture. `draw` None: the fixed rig's set (OBJECT_TYPES, 70%
    primitives, 30% meshes); otherwise `draw`'s types and weights, every size times a factor from `draw.scale`."""
    table = OBJECT_TYPES if draw is None else dict(draw.types)
    names = list(table)
    weights = np.array([OBJECT_TYPES[n][1] for n in names] if draw is None else [table[n] for n in names])
    name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    kind = ALL_OBJECT_TYPES[name][0]
    size, scale, mesh_file = _draw_size(name, rng)
    if draw is not None:
        factor = float(rng.uniform(*draw.scale))
        size = {k: v * factor for k, v in size.items()}
        scale *= factor
    size = {k: round(v, 5) for k, v in size.items()}
    scale = round(scale, 5)
    texture = TEXTURES[int(rng.integers(len(TEXTURES)))] if rng.uniform() < TEXTURED_PROB else None
    return ObjectSpec(
        name, kind, size, _random_color(rng), _random_color(rng), texture, int(rng.integers(2**31)), scale, mesh_file
    )


# ---------------------------------------------------------------- textures


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """(size, size) float32 in ~[0, 1]: bicubic upsampling of a cells x cells random grid."""
    g = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
    return np.clip(cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC), 0, 1)


def make_texture(kind: str, color, color2, seed: int, size: int = TEXTURE_PX) -> np.ndarray:
    """A procedural RGB texture (size, size, 3) uint8: stripes, checker, noise or a label-like patch."""
    rng = np.random.default_rng(seed)
    c1 = np.asarray(color, np.float32)
    c2 = np.asarray(color2, np.float32)
    v, u = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == "stripes":
        ang = rng.uniform(0, np.pi)
        freq = rng.integers(3, 11)
        t = (np.sin(2 * np.pi * freq * (u * np.cos(ang) + v * np.sin(ang))) > 0).astype(np.float32)
    elif kind == "checker":
        n = rng.integers(4, 13)
        t = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(np.float32)
    elif kind == "noise":
        t = 0.6 * _smooth_noise(rng, size, 6) + 0.4 * _smooth_noise(rng, size, 24)
    elif kind == "label":
        t = np.zeros((size, size), np.float32)
        v0, v1 = sorted(rng.uniform(0.15, 0.85, 2))
        t[(v >= v0) & (v <= v1)] = 1.0
        for _ in range(int(rng.integers(3, 9))):  # text-like dashes and patches inside/outside the label
            x0, y0 = rng.uniform(0, 1, 2)
            w, h = rng.uniform(0.03, 0.25), rng.uniform(0.02, 0.08)
            t[(u >= x0) & (u <= x0 + w) & (v >= y0) & (v <= y0 + h)] = rng.uniform(0, 0.4)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    img = c1[None, None] * (1 - t[..., None]) + c2[None, None] * t[..., None]
    img *= 0.85 + 0.3 * _smooth_noise(rng, size, 32)[..., None]  # fine modulation helps stereo matching
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def wood_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A procedural wood-grain RGB texture (size, size, 3) uint8 for the table top."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float32) / size
    warp = _smooth_noise(rng, size, 5) * rng.uniform(2, 5)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (u * rng.uniform(12, 30) + warp))
    grain = _smooth_noise(rng, size, 96)
    t = 0.55 * rings + 0.3 * grain + 0.15 * _smooth_noise(rng, size, 192)
    light = np.array(rng.uniform([0.62, 0.42, 0.22], [0.8, 0.6, 0.38]), np.float32)
    dark = light * rng.uniform(0.45, 0.65)
    img = dark[None, None] * (1 - t[..., None]) + light[None, None] * t[..., None]
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def floor_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A grey speckled floor texture (size, size, 3) uint8."""
    base = rng.uniform(0.3, 0.5)
    t = base * (0.75 + 0.25 * _smooth_noise(rng, size, 8) + 0.15 * _smooth_noise(rng, size, 64))
    return np.clip(np.repeat(t[..., None], 3, axis=2) * 255, 0, 255).astype(np.uint8)


def write_texture(path: Path, image: np.ndarray) -> Path:
    write_rgb(path, image)
    return path


# ---------------------------------------------------------------- meshes with UVs


@dataclass
class MeshData:
    """A triangle mesh with one index per corner: vertices (N, 3), normals (N, 3), uvs (N, 2), faces (F, 3)."""

    vertices: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray

    @property
    def extents(self) -> np.ndarray:
        return self.vertices.max(0) - self.vertices.min(0)

    def write_obj(self, path: Path) -> Path:
        """Wavefront OBJ with v/vt/vn; written with fixed precision so that files are reproducible."""
        path.parent.mkdir(parents=True, exist_ok=True)
        lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in self.vertices]
        lines += [f"vt {a:.6f} {b:.6f}" for a, b in self.uvs]
        lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in self.normals]
        lines += ["f " + " ".join(f"{i}/{i}/{i}" for i in (f + 1)) for f in self.faces]
        path.write_text("\n".join(lines) + "\n")
        return path


def box_mesh(sx: float, sy: float, sz: float) -> MeshData:
    """Box centred at the origin with full extents (sx, sy, sz); each face maps the whole texture."""
    h = np.array([sx, sy, sz]) / 2
    verts, norms, uvs, faces = [], [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a, b = [i for i in range(3) if i != axis]
            n = np.zeros(3)
            n[axis] = sign
            if np.dot(np.cross(np.eye(3)[a], np.eye(3)[b]), n) < 0:  # keep faces counter-clockwise seen from outside
                a, b = b, a
            base = len(verts)
            for ua, vb in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = np.zeros(3)
                p[axis] = sign * h[axis]
                p[a] = (2 * ua - 1) * h[a]
                p[b] = (2 * vb - 1) * h[b]
                verts.append(p)
                norms.append(n)
                uvs.append((ua, vb))
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return MeshData(np.array(verts), np.array(norms), np.array(uvs, float), np.array(faces))


def cylinder_mesh(radius: float, height: float, segments: int = 32) -> MeshData:
    """Cylinder along z centred at the origin: side wraps the texture once, caps map it planarly."""
    th = np.linspace(0, 2 * np.pi, segments + 1)
    c, s = np.cos(th), np.sin(th)
    verts, norms, uvs, faces = [], [], [], []
    for i in range(segments + 1):
        for zz, vv in ((-height / 2, 0.0), (height / 2, 1.0)):
            verts.append((radius * c[i], radius * s[i], zz))
            norms.append((c[i], s[i], 0.0))
            uvs.append((i / segments, vv))
    for i in range(segments):
        a, b, cc, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        faces += [(a, cc, d), (a, d, b)]
    for zz, nz in ((-height / 2, -1.0), (height / 2, 1.0)):
        centre = len(verts)
        verts.append((0.0, 0.0, zz))
        norms.append((0.0, 0.0, nz))
        uvs.append((0.5, 0.5))
        ring = len(verts)
        for i in range(segments + 1):
            verts.append((radius * c[i], radius * s[i], zz))
            norms.append((0.0, 0.0, nz))
            uvs.append((0.5 + 0.5 * c[i], 0.5 + 0.5 * s[i]))
        for i in range(segments):
            f = (centre, ring + i, ring + i + 1) if nz > 0 else (centre, ring + i + 1, ring + i)
            faces.append(f)
    return MeshData(np.array(verts, float), np.array(norms, float), np.array(uvs, float), np.array(faces))


def sphere_mesh(radius: float, n_lat: int = 16, n_lon: int = 32) -> MeshData:
    """UV sphere centred at the origin (latitude/longitude texture mapping)."""
    lat = np.linspace(0, np.pi, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    verts, norms, uvs = [], [], []
    for i, a in enumerate(lat):
        for j, b in enumerate(lon):
            n = (np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a))
            verts.append(tuple(radius * x for x in n))
            norms.append(n)
            uvs.append((j / n_lon, 1 - i / n_lat))
    faces = []
    w = n_lon + 1
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j, (i + 1) * w + j + 1
            if i > 0:
                faces.append((a, c, b))
            if i < n_lat - 1:
                faces.append((b, c, d))
    return MeshData(np.array(verts, float), np.array(norms, float), np.array(uvs, float), np.array(faces))


@cache
def mesh_asset(mesh_file: str) -> MeshData:
    """A pybullet_data mesh normalised to bounding-box centre 0 and largest extent 1, with UVs (spherical
    projection when the file has none). Cached per process."""
    import trimesh

    m = trimesh.load(pybullet_data_path() / mesh_file, force="mesh", process=False)
    v = np.asarray(m.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2) / float(np.max(hi - lo))
    uv = getattr(m.visual, "uv", None)
    if uv is None or len(uv) != len(v):
        d = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
        uv = np.stack([0.5 + np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi), 0.5 + d[:, 2] / 2], axis=1)
    faces = np.asarray(m.faces, dtype=np.int64)
    normals = trimesh.Trimesh(v, faces, process=False).vertex_normals
    return MeshData(v, np.asarray(normals, float), np.asarray(uv, float) % 1.0, faces)


def object_mesh(spec: ObjectSpec) -> MeshData:
    """The visual mesh in the body frame (meshes: normalised; pybullet applies spec.scale as meshScale)."""
    if spec.kind == "box":
        return box_mesh(spec.size["x"], spec.size["y"], spec.size["z"])
    if spec.kind == "cylinder":
        return cylinder_mesh(spec.size["radius"], spec.size["height"])
    if spec.kind == "sphere":
        return sphere_mesh(spec.size["radius"])
    return mesh_asset(spec.mesh_file)


# ---------------------------------------------------------------- ground truth


FINE_OCCUPANCY_CACHE_ENV = "OCCUPANCY_SIM_CACHE_DIR"
FINE_OCCUPANCY_FORMAT = 1  # bump when mesh_asset's normalisation or the voxelisation below changes


def fine_occupancy_cache_dir() -> Path:
    """Where `mesh_fine_occupancy` keeps its results across processes: $OCCUPANCY_SIM_CACHE_DIR, else
    $XDG_CACHE_HOME/workspace-occupancy/mesh-occupancy (~/.cache when XDG_CACHE_HOME is unset)."""
    if os.environ.get(FINE_OCCUPANCY_CACHE_ENV):
        return Path(os.environ[FINE_OCCUPANCY_CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "workspace-occupancy" / "mesh-occupancy"


@cache
def mesh_fine_occupancy(mesh_file: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Solid occupancy of a normalised mesh asset: (matrix (a, b, c) bool, centre of voxel [0,0,0] (3,), pitch).

    trimesh's surface voxelisation at `1 / MESH_VOXELS_PER_EXTENT` (`surface_voxels`: the same voxels, faster), then
    its fill (scipy's binary_fill_holes): only cavities enclosed by the surface are filled, so a mug's open interior
    stays free. The result is kept per process and on disk (`fine_occupancy_cache_dir`), keyed by the asset's
    bytes, the pitch and the trimesh version; a missing, unreadable or unwritable cache only costs the computation.
    """
    import trimesh

    pitch = 1.0 / MESH_VOXELS_PER_EXTENT
    digest = hashlib.sha256((pybullet_data_path() / mesh_file).read_bytes())
    digest.update(f"{FINE_OCCUPANCY_FORMAT} {MESH_VOXELS_PER_EXTENT} {trimesh.__version__}".encode())
    cached = fine_occupancy_cache_dir() / f"{digest.hexdigest()}.npz"
    try:
        with np.load(cached) as z:
            shape = tuple(int(n) for n in z["shape"])
            matrix = np.unpackbits(z["bits"], count=int(np.prod(shape))).reshape(shape).astype(bool)
            return matrix, np.asarray(z["origin"], float), float(z["pitch"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        pass
    md = mesh_asset(mesh_file)
    m = trimesh.Trimesh(md.vertices, md.faces, process=True)
    surface, origin_index = surface_voxels(m.vertices, m.faces, pitch)
    matrix, origin = ndimage.binary_fill_holes(surface), origin_index * pitch
    partial = None
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=cached.parent, suffix=".part", delete=False) as f:
            partial = Path(f.name)
            np.savez(f, bits=np.packbits(matrix), shape=np.asarray(matrix.shape), origin=origin, pitch=pitch)
        os.replace(partial, cached)  # atomic: processes drawing scenes in parallel never read half a file
    except OSError:
        if partial is not None:
            partial.unlink(missing_ok=True)
    return matrix, origin, float(pitch)


def inside_object(spec: ObjectSpec, points_obj: np.ndarray) -> np.ndarray:
    """(N,) bool: body-frame points (N, 3) inside the solid object."""
    p = np.asarray(points_obj, np.float64)
    s = spec.size
    if spec.kind == "box":
        return np.all(np.abs(p) <= np.array([s["x"], s["y"], s["z"]]) / 2, axis=1)
    if spec.kind == "cylinder":
        return (p[:, 0] ** 2 + p[:, 1] ** 2 <= s["radius"] ** 2) & (np.abs(p[:, 2]) <= s["height"] / 2)
    if spec.kind == "sphere":
        return np.sum(p * p, axis=1) <= s["radius"] ** 2
    occ, origin, pitch = mesh_fine_occupancy(spec.mesh_file)
    idx = np.round((p / spec.scale - origin) / pitch).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.asarray(occ.shape)), axis=1)
    out = np.zeros(len(p), bool)
    out[ok] = occ[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    return out


def quat_to_matrix(q_xyzw) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, np.float64) / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def voxelize_object(spec: ObjectSpec, position, quat_xyzw, grid: WorkspaceGrid) -> np.ndarray:
    """(nx, ny, nz) bool: workspace voxels whose centre lies inside the posed object."""
    R = quat_to_matrix(quat_xyzw)
    t = np.asarray(position, np.float64)
    r = spec.bounding_radius + grid.voxel_size
    lo_i, _ = grid.world_to_index((t - r)[None])
    hi_i, _ = grid.world_to_index((t + r)[None])
    shape = np.asarray(grid.shape)
    lo_i = np.clip(lo_i[0], 0, shape)
    hi_i = np.clip(hi_i[0] + 1, 0, shape)
    out = np.zeros(grid.shape, bool)
    if np.any(hi_i <= lo_i):
        return out
    axes = [np.arange(lo_i[a], hi_i[a]) for a in range(3)]
    ii = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    centres = grid.index_to_world(ii)
    inside = inside_object(spec, (centres - t) @ R)  # R^T (x - t), row-vector form
    sel = ii[inside]
    out[sel[:, 0], sel[:, 1], sel[:, 2]] = True
    return out


def object_record(spec: ObjectSpec, label: int, position, quat_xyzw) -> dict:
    """The cameras.json "objects" entry of an object (label = its value in seg/ and occupancy.npz)."""
    return {
        "name": f"{label:02d}_{spec.type}",
        "label": label,
        "kind": spec.kind,
        "type": spec.type,
        "size": spec.size,
        "scale": spec.scale,
        "mesh_file": None if spec.mesh_file is None else f"pybullet_data/{spec.mesh_file}",
        "position": [round(float(x), 6) for x in position],
        "quaternion_xyzw": [round(float(x), 6) for x in quat_xyzw],
        "color": list(spec.color),
        "texture": spec.texture,
    }

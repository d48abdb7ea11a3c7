"""The distance field, its queries and the voxel formats (occupancy/esdf.py, occupancy/formats.py) against brute force:
no model, no server."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from occupancy.esdf import DistanceField, signed_distance, trilinear
from occupancy.formats import POINTCLOUD2_FIELDS, octomap_bt, octomap_grid_problem, pointcloud2
from occupancy.grid import WorkspaceGrid


def brute_force(occupied: np.ndarray, v: float, cap: float):
    """The documented convention, voxel by voxel: (min centre distance to the other side - v / 2), + in free space,
    - inside; capped. Also the nearest other-side voxels' offsets and whether that nearest one is unique."""
    idx = np.argwhere(np.ones(occupied.shape, bool))
    occ_idx, free_idx = np.argwhere(occupied), np.argwhere(~occupied)
    dist = np.empty(len(idx))
    nearest = np.zeros((len(idx), 3))
    unique = np.zeros(len(idx), bool)
    for k, p in enumerate(idx):
        others = free_idx if occupied[tuple(p)] else occ_idx
        sign = -1.0 if occupied[tuple(p)] else 1.0
        if not len(others):
            dist[k] = sign * cap
            continue
        r = np.linalg.norm((others - p).astype(float), axis=1)
        order = np.argsort(r, kind="stable")
        dist[k] = sign * min(r[order[0]] * v - v / 2, cap)
        nearest[k] = others[order[0]] - p
        unique[k] = len(r) == 1 or r[order[1]] > r[order[0]] + 1e-9
    shape = occupied.shape
    return dist.reshape(shape), nearest.reshape(*shape, 3), unique.reshape(shape)


def _random_cases(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        shape = tuple(int(s) for s in rng.integers(1, 11, 3))
        v = float(rng.choice([0.005, 0.01, 0.02, 0.03]))
        cap = float(rng.uniform(0.5, 8.0)) * v
        occupied = rng.random(shape) < rng.uniform(0.02, 0.6)
        yield occupied, v, cap


CASES = list(_random_cases(30)) + [
    (np.zeros((4, 5, 6), bool), 0.01, 0.05),  # nothing occupied: all +cap
    (np.ones((4, 5, 6), bool), 0.01, 0.05),  # all occupied: all -cap
    (np.pad(np.ones((1, 1, 1), bool), 4), 0.01, 0.2),  # one occupied voxel
    (np.pad(np.zeros((1, 1, 1), bool), 3, constant_values=True), 0.02, 0.2),  # one free voxel
]


@pytest.mark.parametrize("case", range(len(CASES)))
@pytest.mark.parametrize("threads", [1, 2])
def test_signed_distance_is_exact(case, threads):
    occupied, v, cap = CASES[case]
    distance, gradient = signed_distance(occupied, v, cap, threads=threads)
    expected, nearest, unique = brute_force(occupied, v, cap)
    assert distance.dtype == np.float32 and distance.shape == occupied.shape
    assert gradient.dtype == np.float32 and gradient.shape == (*occupied.shape, 3)
    np.testing.assert_allclose(distance, expected, rtol=0, atol=1e-6)
    # inside convention: every occupied voxel is negative, every free one positive, |d| >= v / 2
    assert np.all(distance[occupied] < 0) and np.all(distance[~occupied] > 0)
    assert np.all(np.abs(distance) >= min(v / 2, cap) - 1e-7)
    # gradient: unit below the cap, 0 at the cap; away from ties it is the direction to / from the nearest voxel
    below = np.abs(expected) < cap - 1e-6
    norms = np.linalg.norm(gradient, axis=-1)
    np.testing.assert_allclose(norms[below], 1.0, atol=1e-6)
    assert np.all(norms[np.abs(expected) >= cap - 1e-9] == 0)
    towards = nearest / np.maximum(np.linalg.norm(nearest, axis=-1, keepdims=True), 1e-12)
    direction = np.where(occupied[..., None], towards, -towards)  # free: away from it; occupied: towards the free
    sel = below & unique
    np.testing.assert_allclose(gradient[sel], direction[sel], atol=1e-6)
    if sel.any() and gradient.shape[0] > 2:  # and it agrees in sign with the field's finite differences
        fd = np.gradient(distance.astype(np.float64), v, axis=0)
        interior = np.zeros_like(sel)
        interior[1:-1] = True
        strong = sel & interior & (np.abs(fd) > 0.9) & (np.abs(direction[..., 0]) > 0.9)
        assert np.all(np.sign(fd[strong]) == np.sign(gradient[..., 0][strong]))


def test_signed_distance_without_gradient_and_bad_input():
    occupied = np.zeros((5, 5, 5), bool)
    occupied[2, 2, 2] = True
    d, g = signed_distance(occupied, 0.01, 0.1, gradient=False)
    assert g is None and d[2, 2, 2] == np.float32(-0.005) and d[2, 2, 3] == np.float32(0.005)
    assert np.isclose(d[0, 0, 0], np.sqrt(12) * 0.01 - 0.005)
    with pytest.raises(ValueError, match=r"3-d grid, got shape \[5, 5\]"):
        signed_distance(occupied[0], 0.01, 0.1)
    with pytest.raises(ValueError, match="max_distance must be positive, got 0.01, -0.1"):
        signed_distance(occupied, 0.01, -0.1)
    stages = []
    signed_distance(occupied, 0.01, 0.1, check=stages.append)
    assert stages and set(stages) == {"esdf"}


def _field(seed=3, shape=(7, 6, 5), v=0.02, cap=0.1, origin=(-0.1, 0.04, 0.0)):
    occupied = np.random.default_rng(seed).random(shape) < 0.15
    grid = WorkspaceGrid(origin, tuple(np.asarray(origin) + np.asarray(shape) * v), v)
    assert grid.shape == shape
    distance, gradient = signed_distance(occupied, v, cap)
    return DistanceField(grid, grid, distance, gradient, 0.5, cap, "occupied"), occupied


def test_trilinear_queries_agree_with_the_grid_at_voxel_centres():
    field, _ = _field()
    centres = field.grid.centers()
    d, g, inside = field.at(centres)
    assert inside.all()
    np.testing.assert_allclose(d, field.distance.reshape(-1), rtol=0, atol=1e-7)
    np.testing.assert_allclose(g, field.gradient.reshape(-1, 3), rtol=0, atol=1e-7)
    # half way between two neighbours along each axis: the mean of the two
    v = field.grid.voxel_size
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        mids = (centres.reshape(*field.grid.shape, 3)[tuple(a)] + 0.5 * v * np.eye(3)[axis]).reshape(-1, 3)
        expected = 0.5 * (field.distance[tuple(a)] + field.distance[tuple(b)]).reshape(-1)
        np.testing.assert_allclose(field.at(mids)[0], expected, rtol=0, atol=1e-6)
    # scipy's map_coordinates (order 1, edges clamped) is the independent oracle at random points in the box
    rng = np.random.default_rng(0)
    pts = rng.uniform(field.grid.origin, field.grid.extent_max, (500, 3))
    u = ((pts - field.grid.origin) / v - 0.5).T
    oracle = ndimage.map_coordinates(field.distance.astype(np.float64), u, order=1, mode="nearest")
    np.testing.assert_allclose(trilinear(field.distance, field.grid, pts), oracle, rtol=0, atol=1e-6)


def test_queries_outside_the_box():
    field, _ = _field()
    lo, hi = field.grid.origin, field.grid.extent_max
    outside = np.array([lo - 1e-4, hi + [0.0, 0.0, 1e-3], [lo[0], hi[1] + 1.0, lo[2]]])
    d, g, inside = field.at(outside)
    assert not inside.any() and np.all(d == np.float32(field.max_distance)) and not g.any()
    # on the faces: inside, the border voxel's value (clamped)
    d, _, inside = field.at(np.array([lo, hi]))
    assert inside.all()
    assert d[0] == field.distance[0, 0, 0] and d[1] == field.distance[-1, -1, -1]


def test_collision_flags_match_brute_force():
    field, occupied = _field(seed=5, shape=(9, 8, 7), v=0.01, cap=0.08)
    v = field.grid.voxel_size
    bf, _, _ = brute_force(occupied, v, field.max_distance)
    rng = np.random.default_rng(1)
    # spheres at random points in and around the box
    centres = rng.uniform(field.grid.origin - 0.02, field.grid.extent_max + 0.02, (2000, 3))
    radii = rng.uniform(0.0, 0.07, 2000)
    clearance, colliding, inside = field.clearance(centres, radii)
    u = ((centres - field.grid.origin) / v - 0.5).T
    oracle = ndimage.map_coordinates(bf, u, order=1, mode="nearest") - radii
    box = np.all((centres >= field.grid.origin) & (centres <= field.grid.extent_max), axis=1)
    oracle[~box] = field.max_distance - radii[~box]
    assert np.array_equal(inside, box)
    np.testing.assert_allclose(clearance, oracle, rtol=0, atol=1e-6)
    clear = np.abs(oracle) > 1e-6
    assert np.array_equal(colliding[clear], oracle[clear] < 0)
    assert colliding.any() and (~colliding).any()
    # spheres centred on voxel centres collide exactly when an occupied voxel's cube lies within the radius along
    # the centre-to-centre line (the convention's d = min centre distance - v / 2), and always inside occupied ones
    centres = field.grid.centers()
    radii = rng.uniform(0.0, 0.05, len(centres))
    _, colliding, _ = field.clearance(centres, radii)
    occ_idx = np.argwhere(occupied)
    nearest = np.array([np.min(np.linalg.norm(occ_idx - i, axis=1)) for i in np.argwhere(np.ones(occupied.shape))])
    expected = occupied.reshape(-1) | (nearest * v - v / 2 < radii)
    margin = np.abs(nearest * v - v / 2 - radii) > 1e-6
    assert np.array_equal(colliding[margin], expected[margin])


def test_pointcloud2_buffer_decodes_to_the_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (37, 3)).astype(np.float32)
    alpha = rng.uniform(0, 1, 37).astype(np.float32)
    cloud = pointcloud2(pts, alpha)
    header = cloud.header()
    assert header["height"] == 1 and header["width"] == 37 and header["point_step"] == 16
    assert header["row_step"] == 16 * 37 and header["is_bigendian"] is False and len(cloud.data) == 16 * 37
    assert header["fields"] == [dict(f) for f in POINTCLOUD2_FIELDS]
    assert [(f["name"], f["offset"], f["datatype"], f["count"]) for f in header["fields"]] == [
        ("x", 0, 7, 1),
        ("y", 4, 7, 1),
        ("z", 8, 7, 1),
        ("alpha", 12, 7, 1),
    ]
    dtype = np.dtype({"names": [f["name"] for f in header["fields"]], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12]})
    back = np.frombuffer(cloud.data, dtype)
    assert np.array_equal(np.stack([back["x"], back["y"], back["z"]], 1), pts)
    assert np.array_equal(back["alpha"], alpha)
    assert np.array_equal(np.frombuffer(cloud.data, "<f4").reshape(-1, 4)[:, :3], pts)  # plain x, y, z, alpha rows


def test_octomap_lattice_check():
    assert octomap_grid_problem(WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)) is None
    assert octomap_grid_problem(WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.03)) is not None  # -0.4 / 0.03
    field, problem = octomap_grid_problem(WorkspaceGrid((-0.295, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01))
    assert field == "bounds_min" and "lattice" in problem


def read_octomap(data: bytes, tmp_path):
    """The .bt bytes read back by the OctoMap library (through pyoctomap, which reads files)."""
    pyoctomap = pytest.importorskip("pyoctomap")
    path = tmp_path / "grid.bt"
    path.write_bytes(data)
    tree = pyoctomap.OcTree(0.1)
    assert tree.readBinary(str(path))
    return tree


def octomap_states(tree, grid: WorkspaceGrid) -> np.ndarray:
    """(nx, ny, nz) uint8 read from the tree at every voxel centre: 1 occupied leaf, 0 free leaf, 255 no node."""
    out = np.full(grid.shape, 255, np.uint8)
    for (i, j, k), c in zip(np.argwhere(np.ones(grid.shape, bool)), grid.centers(), strict=True):
        node = tree.search(c)
        if node is not None:
            try:
                out[i, j, k] = 1 if tree.isNodeOccupied(node) else 0
            except Exception:  # pyoctomap raises for a missing node
                pass
    return out


def occupied_leaf_cells(tree, grid: WorkspaceGrid) -> set[tuple[int, int, int]]:
    """The grid indices covered by the tree's occupied leaves (a pruned leaf covers several voxels)."""
    cells = set()
    for leaf in tree.begin_leafs():
        if not tree.isNodeOccupied(leaf):
            continue
        n = int(round(leaf.getSize() / grid.voxel_size))
        offsets = (np.arange(n) - (n - 1) / 2) * grid.voxel_size
        centre = np.asarray(leaf.getCoordinate(), dtype=np.float64)
        for c in np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3) + centre:
            idx, inside = grid.world_to_index(c[None])
            assert inside[0], f"an occupied leaf at {c} outside the grid"
            cells.add(tuple(int(x) for x in idx[0]))
    return cells


def test_octomap_tree_has_the_grid_leaves(tmp_path):
    pytest.importorskip("pyoctomap")
    grid = WorkspaceGrid((-0.06, -0.1, 0.0), (0.06, 0.04, 0.08), 0.02)
    rng = np.random.default_rng(2)
    state = rng.choice(np.array([0, 1, 255], np.uint8), grid.shape, p=[0.6, 0.25, 0.15])
    state[1:3, 1:3, 0:2] = 1  # eight occupied voxels under one OctoMap parent: the library prunes them to one leaf
    stages = []
    data = octomap_bt(state, grid, stages.append)
    assert data.startswith(b"# Octomap OcTree binary file") and "voxels" in stages
    tree = read_octomap(data, tmp_path)
    assert tree.getResolution() == pytest.approx(0.02)
    assert np.array_equal(octomap_states(tree, grid), state)
    assert any(leaf.getSize() > 1.5 * grid.voxel_size for leaf in tree.begin_leafs())  # the pruned block
    # and the occupied leaves, walked by the library (pruned ones cover 2^k voxels a side), are the occupied voxels
    assert occupied_leaf_cells(tree, grid) == {tuple(i) for i in np.argwhere(state == 1)}
    with pytest.raises(ValueError, match="bounds_min"):
        octomap_bt(state, WorkspaceGrid((-0.05, -0.1, 0.0), (0.07, 0.04, 0.08), 0.02))

"""The workspace voxel grid: shapes, index <-> world maps, sub-grids and the ray/box slab test."""

from __future__ import annotations

import numpy as np
import pytest

from occupancy.grid import GridError, WorkspaceGrid

LO, HI = (-0.3, -0.4, 0.0), (0.3, 0.4, 0.3)


@pytest.fixture
def grid() -> WorkspaceGrid:
    return WorkspaceGrid(LO, HI, 0.01)


# ---------------------------------------------------------------- shape and centres


@pytest.mark.parametrize("voxel_size,shape", [(0.01, (60, 80, 30)), (0.02, (30, 40, 15))])
def test_shape(voxel_size, shape):
    g = WorkspaceGrid(LO, HI, voxel_size)
    assert g.shape == shape
    assert g.num_voxels == np.prod(shape)
    np.testing.assert_allclose(g.origin, LO)
    np.testing.assert_allclose(g.extent_max, HI, atol=1e-12)
    assert g.to_dict() == {
        "origin": list(LO),
        "voxel_size": voxel_size,
        "shape": list(shape),
        "axis_order": "xyz",
    }


def test_shape_rounds_up_partial_voxels():
    g = WorkspaceGrid((0.0, 0.0, 0.0), (0.25, 0.1, 0.3), 0.1)
    assert g.shape == (3, 1, 3)
    np.testing.assert_allclose(g.extent_max, [0.3, 0.1, 0.3], atol=1e-12)


def test_centres_c_order_matches_index_to_world(grid):
    g = WorkspaceGrid(LO, HI, 0.05)
    centres = g.centers()
    assert centres.shape == (g.num_voxels, 3)
    idx = np.indices(g.shape).reshape(3, -1).T  # C-order over (x, y, z): z fastest
    np.testing.assert_allclose(centres, g.index_to_world(idx), atol=1e-12)
    vol = centres.reshape(*g.shape, 3)
    i, j, k = 3, 7, 2
    np.testing.assert_allclose(vol[i, j, k], np.asarray(LO) + (np.array([i, j, k]) + 0.5) * 0.05, atol=1e-12)
    # z varies fastest, x slowest
    assert centres[1, 2] > centres[0, 2] and centres[1, 0] == centres[0, 0]
    np.testing.assert_allclose(centres[0], np.asarray(LO) + 0.025)
    np.testing.assert_allclose(centres[-1], g.extent_max - 0.025)
    # the full-resolution grid agrees too
    np.testing.assert_allclose(
        grid.centers()[::997], grid.index_to_world(np.indices(grid.shape).reshape(3, -1).T[::997])
    )


# ---------------------------------------------------------------- world <-> index


def test_world_to_index_round_trip(grid):
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(0, n, 1000) for n in grid.shape], axis=1)
    back, inside = grid.world_to_index(grid.index_to_world(idx))
    assert back.dtype == np.int64
    np.testing.assert_array_equal(back, idx)
    assert inside.all()


def test_world_to_index_contains_point(grid):
    rng = np.random.default_rng(1)
    p = rng.uniform(LO, HI, size=(5000, 3))
    idx, inside = grid.world_to_index(p)
    assert inside.all() and grid.contains(p).all()
    lo_corner = grid.origin + idx * grid.voxel_size
    assert np.all(lo_corner <= p + 1e-12) and np.all(p < lo_corner + grid.voxel_size + 1e-12)


@pytest.mark.parametrize(
    "point",
    [(-0.31, 0.0, 0.1), (0.0, -0.41, 0.1), (0.0, 0.0, -0.001), (0.3001, 0.0, 0.1), (0.0, 0.4001, 0.1), (0, 0, 0.35)],
)
def test_world_to_index_outside(grid, point):
    _, inside = grid.world_to_index(np.array([point]))
    assert not inside[0]
    assert not grid.contains(np.array([point]))[0]


def test_world_to_index_min_corner_is_voxel_zero(grid):
    idx, inside = grid.world_to_index(np.array([LO]))
    np.testing.assert_array_equal(idx[0], [0, 0, 0])
    assert inside[0]


# ---------------------------------------------------------------- construction and sub-grids


@pytest.mark.parametrize(
    "lo,hi,size,field_name",
    [
        ((0, 0, 0), (1, 1, 1), 0.0, "voxel_size"),
        ((0, 0, 0), (1, 1, 1), -0.01, "voxel_size"),
        ((0, 0, 0), (1, 1, 1), float("nan"), "voxel_size"),
        ((0, 0, 0), (1, 0, 1), 0.1, "bounds_max"),
        ((0, 0, 0), (1, -1, 1), 0.1, "bounds_max"),
        ((0, float("nan"), 0), (1, 1, 1), 0.1, "bounds_min"),
        ((0, 0), (1, 1, 1), 0.1, "bounds_min"),
    ],
)
def test_grid_construction_errors(lo, hi, size, field_name):
    with pytest.raises(GridError) as e:
        WorkspaceGrid(lo, hi, size)
    assert e.value.field == field_name
    assert str(e.value).startswith(field_name + ": ")


def test_sub_grid_defaults_and_resolution(grid):
    same = grid.sub_grid()
    assert same == grid
    coarse = grid.sub_grid(voxel_size=0.02)
    assert coarse.shape == (30, 40, 15)
    sub = grid.sub_grid((-0.1, 0.0, 0.0), (0.1, 0.2, 0.1), 0.005)
    assert sub.shape == (40, 40, 20)
    np.testing.assert_allclose(sub.origin, [-0.1, 0.0, 0.0])
    # the boundary itself is allowed, with a 1e-6 m tolerance
    grid.sub_grid((-0.3 - 5e-7, -0.4, 0.0), (0.3, 0.4, 0.3 + 5e-7))


def test_sub_grid_bounds_within_the_tolerance_lie_on_the_face(grid):
    """Found by fuzzing: bounds up to 1e-6 m outside the workspace (float32 round-off) used to grow the grid by a
    whole layer of voxels outside it (31 x 41 x 16 at 2 cm, or 26 instead of 25 voxels for a 5 cm box at 2 mm)."""
    whole = grid.sub_grid((-0.3 - 5e-7, -0.4 - 5e-7, -5e-7), (0.3 + 5e-7, 0.4 + 5e-7, 0.3 + 5e-7), 0.02)
    assert whole.shape == (30, 40, 15)
    assert whole.bounds_min == (-0.3, -0.4, 0.0) and whole.bounds_max == (0.3, 0.4, 0.3)
    corner = grid.sub_grid((0.25, 0.35, 0.25), np.float32([0.3, 0.4, 0.3]).tolist(), 0.002)
    assert corner.shape == (25, 25, 25)
    assert np.all(corner.extent_max <= np.asarray(grid.bounds_max) + 1e-12)


@pytest.mark.parametrize(
    "lo,hi,field_name",
    [
        ((-0.5, 0.0, 0.0), (0.1, 0.1, 0.1), "bounds_min"),  # outside the workspace
        ((0.0, 0.0, -1e-3), (0.1, 0.1, 0.1), "bounds_min"),
        ((0.0, 0.0, 0.0), (0.1, 0.5, 0.1), "bounds_max"),
        ((0.0, 0.0, 0.0), (0.1, 0.1, 0.31), "bounds_max"),
        ((0.1, 0.0, 0.0), (0.0, 0.1, 0.1), "bounds_max"),  # inverted
        ((0.0, 0.0, 0.1), (0.1, 0.1, 0.1), "bounds_max"),  # empty
        ((np.nan, 0.0, 0.0), (0.1, 0.1, 0.1), "bounds_min"),  # non-finite
        ((0.0, 0.0, 0.0), (0.1, np.inf, 0.1), "bounds_max"),
        ((0.0, 0.0, 0.0), (0.1, 0.1, -np.inf), "bounds_max"),
        ((0.0, 0.0), (0.1, 0.1, 0.1), "bounds_min"),  # wrong shape
        ((0.0, 0.0, 0.0), (0.1, 0.1, 0.1, 0.1), "bounds_max"),
    ],
)
def test_sub_grid_errors_name_the_field(grid, lo, hi, field_name):
    with pytest.raises(GridError) as e:
        grid.sub_grid(lo, hi)
    assert e.value.field == field_name
    assert str(e.value).startswith(field_name + ": ")


@pytest.mark.parametrize("size", [0.0, -0.01, float("nan"), float("inf")])
def test_sub_grid_bad_voxel_size(grid, size):
    with pytest.raises(GridError) as e:
        grid.sub_grid(voxel_size=size)
    assert e.value.field == "voxel_size"


# ---------------------------------------------------------------- ray / box intersection


def _bisect(grid, o, d, t_out, t_in, iters=80):
    """Boundary between an outside and an inside parameter along o + t d, using only `contains`."""
    for _ in range(iters):
        mid = 0.5 * (t_out + t_in)
        if grid.contains((o + mid * d)[None])[0]:
            t_in = mid
        else:
            t_out = mid
    return 0.5 * (t_out + t_in)


def _brute_force(grid, o, d, t_max=10.0, n=20001):
    """(t_entry, t_exit) of the ray (t >= 0) through the closed box by dense sampling + bisection, or None."""
    t = np.linspace(0.0, t_max, n)
    inside = grid.contains(o + t[:, None] * d)
    if not inside.any():
        return None
    first, last = np.argmax(inside), n - 1 - np.argmax(inside[::-1])
    t_in = 0.0 if first == 0 else _bisect(grid, o, d, t[first - 1], t[first])
    t_out = _bisect(grid, o, d, t[last + 1], t[last])
    return t_in, t_out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ray_intersect_against_brute_force(grid, seed):
    rng = np.random.default_rng(seed)
    n = 300
    origins = rng.uniform(-1.5, 1.5, size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    dirs *= rng.uniform(0.5, 2.0, size=(n, 1)) / np.linalg.norm(dirs, axis=1, keepdims=True)  # not unit length
    # aim half of them at random points inside the box so that there are plenty of hits
    targets = rng.uniform(LO, HI, size=(n // 2, 3))
    dirs[: n // 2] = (targets - origins[: n // 2]) * rng.uniform(0.3, 1.0, size=(n // 2, 1))
    t_near, t_far, hit = grid.ray_intersect(origins, dirs)
    assert t_near.shape == t_far.shape == hit.shape == (n,)
    assert hit[: n // 2].all() and 0 < hit[n // 2 :].sum() < n // 2
    for i in range(n):
        ref = _brute_force(grid, origins[i], dirs[i])
        if ref is None:
            assert not hit[i], i
            continue
        assert hit[i], i
        assert t_near[i] == pytest.approx(ref[0], abs=1e-9)
        assert t_far[i] == pytest.approx(ref[1], abs=1e-9)


def test_ray_intersect_misses(grid):
    origins = np.array(
        [
            [-1.0, 0.0, 0.1],  # box behind the ray
            [0.0, 0.0, 1.0],  # straight up, above the box
            [-1.0, 1.0, 0.1],  # passes beside the box
            [-1.0, 0.0, 0.5],  # parallel to x, above the box (zero y and z direction)
            [0.0, -0.5, 0.1],  # parallel to z, beside the box
        ]
    )
    dirs = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    _, _, hit = grid.ray_intersect(origins, dirs)
    assert not hit.any()


def test_ray_intersect_from_inside_starts_at_zero(grid):
    rng = np.random.default_rng(5)
    origins = rng.uniform(LO, HI, size=(200, 3))
    dirs = rng.normal(size=(200, 3))
    t_near, t_far, hit = grid.ray_intersect(origins, dirs)
    assert hit.all()
    np.testing.assert_array_equal(t_near, 0.0)
    for i in range(200):
        ref = _brute_force(grid, origins[i], dirs[i])
        assert ref[0] == 0.0
        assert t_far[i] == pytest.approx(ref[1], abs=1e-9)


def test_ray_intersect_axis_parallel(grid):
    z0 = -0.0  # a negative zero direction component must behave like +0
    origins = np.array(
        [
            [-1.0, 0.1, 0.2],
            [1.0, -0.2, 0.05],
            [0.1, -2.0, 0.1],
            [0.1, 0.2, 3.0],
            [0.1, 0.2, 0.1],  # inside, going down
        ]
    )
    dirs = np.array([[1.0, 0.0, 0.0], [-2.0, z0, 0.0], [0.0, 0.5, z0], [0.0, 0.0, -1.0], [z0, 0.0, -1.0]])
    t_near, t_far, hit = grid.ray_intersect(origins, dirs)
    assert hit.all()
    np.testing.assert_allclose(t_near, [0.7, 0.35, 3.2, 2.7, 0.0], atol=1e-12)
    np.testing.assert_allclose(t_far, [1.3, 0.65, 4.8, 3.0, 0.1], atol=1e-12)


def test_ray_intersect_on_a_face_is_finite(grid):
    # Rays lying in a face or along an edge of the (closed) box: a zero direction component with the origin
    # exactly on that slab's plane. They touch the box and must not produce NaN.
    origins = np.array(
        [
            [-1.0, -0.4, 0.1],  # in the y = min face
            [-1.0, 0.4, 0.1],  # in the y = max face
            [0.0, 0.1, 0.3],  # on the z = max face, moving along x
            [0.3, 0.4, -1.0],  # along the x = max, y = max edge
        ]
    )
    dirs = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t_near, t_far, hit = grid.ray_intersect(origins, dirs)
    assert np.all(np.isfinite(t_near)) and np.all(np.isfinite(t_far))
    assert hit.all()
    np.testing.assert_allclose(t_near, [0.7, 0.7, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(t_far, [1.3, 1.3, 0.3, 1.3], atol=1e-12)
    for i in range(len(origins)):
        ref = _brute_force(grid, origins[i], dirs[i])
        assert ref == pytest.approx((t_near[i], t_far[i]), abs=1e-9)


def test_ray_intersect_accepts_lists(grid):
    t_near, t_far, hit = grid.ray_intersect([[-1.0, 0.0, 0.1]], [[1.0, 0.0, 0.0]])
    assert hit[0] and t_near[0] == pytest.approx(0.7) and t_far[0] == pytest.approx(1.3)


def test_centre_is_the_middle_of_the_box_not_of_the_rounded_up_grid():
    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.07)  # 0.07 divides no side: the grid reaches past
    np.testing.assert_allclose(grid.centre, (0.0, 0.0, 0.15))
    assert (grid.extent_max > np.asarray(grid.bounds_max)).all()

"""The caller's frame in the client: T_frame_workspace goes over the wire, and grids answered with a T_frame_grid
map indices to points in the answer's frame (and back)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occupancy_client.results import Grid

T = np.array([[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.7], [0.0, 0.0, 0.0, 1.0]])


def test_the_transform_goes_over_the_wire(make_client, recorder, view):
    client = make_client(recorder)
    client.occupancy(view, voxels=None, points=[[0.5, 0.0, 0.8]], frame_id="base_link", T_frame_workspace=T)
    body = json.loads(recorder.requests[-1].content)
    assert body["frame_id"] == "base_link" and np.allclose(body["T_frame_workspace"], T)
    with pytest.raises(ValueError, match="4x4"):
        client.occupancy(view, frame_id="base_link", T_frame_workspace=np.eye(3))


def test_a_posed_grid_maps_indices_into_the_answers_frame():
    origin = np.array([-0.3, -0.4, 0.0])
    pose = T.copy()
    pose[:3, 3] = T[:3, :3] @ origin + T[:3, 3]
    grid = Grid(origin, 0.1, (6, 8, 3), "base_link", T_frame_grid=pose)
    plain = Grid(origin, 0.1, (6, 8, 3))
    idx = np.array([[0, 0, 0], [5, 7, 2], [2, 3, 1]])
    ws = plain.index_to_world(idx)
    np.testing.assert_allclose(grid.index_to_world(idx), ws @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    back, inside = grid.world_to_index(grid.index_to_world(idx))
    assert (back == idx).all() and inside.all()
    np.testing.assert_allclose(grid.centers()[5, 7, 2], grid.index_to_world([[5, 7, 2]])[0], atol=1e-12)

"""Surface voxelisation of a triangle mesh by edge subdivision, as trimesh 5.2's `voxelize_subdivide` computes it, in a
compiled loop over the triangles instead of whole-mesh array passes (a normalised pybullet asset at 96 voxels per
extent: about 9 s in trimesh 5.2, a fraction of a second here).

trimesh bisects every edge longer than pitch / edge_factor at its midpoint, in at most `max_iter` rounds, and marks
the voxel of every vertex it ends with. An edge's split and its midpoint depend on the edge alone, so each triangle can
be refined on its own: the same vertices come out, hence the same voxels (tests/test_sim.py holds the two equal).
"""

from __future__ import annotations

import numpy as np

from occupancy.compiled import compiled


@compiled
def _squared_length(a, b):  # pragma: no cover - compiled
    """|a - b|^2 of 3-vectors, summed in numpy's order for a row: (dx^2 + dy^2) + dz^2."""
    dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return (dx * dx + dy * dy) + dz * dz


@compiled
def _mark(point, pitch, lo, marks):  # pragma: no cover - compiled
    i = int(np.rint(point[0] / pitch)) - lo[0]
    j = int(np.rint(point[1] / pitch)) - lo[1]
    k = int(np.rint(point[2] / pitch)) - lo[2]
    marks[i, j, k] = True


@compiled
def _mark_subdivided_faces(vertices, faces, max_edge, max_iter, pitch, lo, marks):  # pragma: no cover - compiled
    """marks[rint(v / pitch) - lo] = True for every vertex v of the triangles `faces` (F, 3) of `vertices` (N, 3)
    float64 after trimesh's subdivision: an edge longer than max_edge is bisected at its midpoint; a triangle with
    one such edge becomes 2 (the midpoint joined to the opposite corner), with two of them 3 (the corner between
    them cut off, the rest along its shorter diagonal), with three the regular 4. Returns False where an edge is
    still too long after max_iter rounds (trimesh raises then)."""
    stack = np.empty((4 * max_iter + 8, 3, 3))
    levels = np.empty(4 * max_iter + 8, np.int64)
    corner = np.empty((3, 3))
    mid = np.empty((3, 3))
    split = np.zeros(3, np.bool_)
    for f in range(faces.shape[0]):
        for c in range(3):
            stack[0, c] = vertices[faces[f, c]]
        levels[0] = 0
        top = 1
        while top > 0:
            top -= 1
            corner[:] = stack[top]
            level = levels[top]
            count = 0
            for e in range(3):
                a, b = corner[e], corner[(e + 1) % 3]
                split[e] = np.sqrt(_squared_length(a, b)) > max_edge
                if split[e]:
                    count += 1
                    for axis in range(3):
                        mid[e, axis] = (a[axis] + b[axis]) / 2.0
                    _mark(mid[e], pitch, lo, marks)
            if count == 0:
                continue
            if level >= max_iter:
                return False
            children = 0
            if count == 1:
                j = 0 if split[0] else (1 if split[1] else 2)
                a, b, c = corner[j], corner[(j + 1) % 3], corner[(j + 2) % 3]
                p = mid[j]
                stack[top + 0, 0], stack[top + 0, 1], stack[top + 0, 2] = a, p, c
                stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = p, b, c
                children = 2
            elif count == 2:
                j = ((0 if not split[0] else (1 if not split[1] else 2)) + 1) % 3
                a, b, c = corner[j], corner[(j + 1) % 3], corner[(j + 2) % 3]
                p, q = mid[j], mid[(j + 1) % 3]
                stack[top + 0, 0], stack[top + 0, 1], stack[top + 0, 2] = p, b, q
                if _squared_length(a, q) <= _squared_length(p, c):
                    stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = a, p, q
                    stack[top + 2, 0], stack[top + 2, 1], stack[top + 2, 2] = a, q, c
                else:
                    stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = a, p, c
                    stack[top + 2, 0], stack[top + 2, 1], stack[top + 2, 2] = p, q, c
                children = 3
            else:
                m0, m1, m2 = mid[0], mid[1], mid[2]
                stack[top + 0, 0], stack[top + 0, 1], stack[top + 0, 2] = corner[0], m0, m2
                stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = m0, corner[1], m1
                stack[top + 2, 0], stack[top + 2, 1], stack[top + 2, 2] = m2, m1, corner[2]
                stack[top + 3, 0], stack[top + 3, 1], stack[top + 3, 2] = m0, m1, m2
                children = 4
            for child in range(children):
                levels[top + child] = level + 1
            top += children
    return True


def surface_voxels(
    vertices: np.ndarray, faces: np.ndarray, pitch: float, max_iter: int = 10, edge_factor: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """The voxels (pitch, voxel i centred at i * pitch) that hold a vertex of the mesh subdivided until no edge is
    longer than pitch / edge_factor, as trimesh's `voxelize_subdivide`: (matrix (a, b, c) bool, index of its voxel
    [0, 0, 0] (3,) int64). vertices (N, 3) float, faces (F, 3) int. ValueError where max_iter rounds leave an edge
    too long, as trimesh."""
    vertices = np.ascontiguousarray(vertices, np.float64)
    faces = np.ascontiguousarray(faces, np.int64)
    # the compiled loop reads and writes without bounds checks: what it indexes is checked here
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0 or not np.all(np.isfinite(vertices)):
        raise ValueError(f"vertices must be (N >= 1, 3) finite numbers, got shape {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or (len(faces) and (faces.min() < 0 or faces.max() >= len(vertices))):
        raise ValueError(f"faces must be (F, 3) indices into the {len(vertices)} vertices")
    if not (np.isfinite(pitch) and pitch > 0 and np.all(np.abs(vertices) / pitch < 2**62)):
        raise ValueError(f"pitch must be a positive number at which the vertices' voxel indices fit, got {pitch}")
    if not (isinstance(max_iter, int) and max_iter >= 0):
        raise ValueError(f"max_iter must be an integer >= 0, got {max_iter!r}")
    hit = np.round(vertices / pitch).astype(np.int64)
    lo, hi = hit.min(axis=0), hit.max(axis=0)  # midpoints lie between their edge's ends, so within these too
    marks = np.zeros(tuple(hi - lo + 1), bool)
    marks[tuple((hit - lo).T)] = True
    if not _mark_subdivided_faces(vertices, faces, pitch / edge_factor, max_iter, float(pitch), lo, marks):
        raise ValueError("max_iter exceeded!")
    return marks, lo

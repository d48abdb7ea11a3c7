"""Rendering our OpenCV cameras with pybullet's TinyRenderer (CPU, DIRECT mode).

The view matrix is the OpenGL camera (optical frame with y and z flipped) from `T_cam_world`, the projection a
symmetric frustum from fx, fy and near/far; both column-major as pybullet wants them. TinyRenderer then behaves
like a pinhole with principal point (W/2, H/2 - 1) -- half a pixel off the textbook (W/2 - 0.5, H/2 - 0.5) -- which
the rig's K carries (rig.json "render"; verified in tests/test_sim_rig.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pybullet as p

from occupancy.camera import Camera

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def view_matrix(camera: Camera) -> list[float]:
    """pybullet view matrix (16,) column-major: the OpenGL eye frame (x right, y up, z backward) from world."""
    return (_GL_FROM_CV @ camera.T_cam_world).T.reshape(-1).tolist()


def projection_matrix(camera: Camera, near: float, far: float, shift: tuple[float, float] = (0.0, 0.0)) -> list[float]:
    """pybullet projection matrix (16,) column-major: OpenGL frustum with focal lengths fx, fy; symmetric unless
    `shift` (dx, dy) px moves the principal point off TinyRenderer's natural one (an off-axis frustum)."""
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    w, h = camera.width, camera.height
    P = np.array(
        [
            [2 * fx / w, 0, 0, 0],
            [0, 2 * fy / h, 0, 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0],
        ]
    )
    if shift[0] != 0.0 or shift[1] != 0.0:
        # x_ndc = P00 x/z - P02 and v = (1 - y_ndc) H/2 with y_ndc = -P11 y/z - P12 (z forward, y down)
        P[0, 2] = -2.0 * shift[0] / w
        P[1, 2] = 2.0 * shift[1] / h
    return P.T.reshape(-1).tolist()


def buffer_to_depth(depth_buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer values d in [0, 1] -> z-depth (m) float32, NaN where nothing was drawn (d = 1)."""
    d = np.asarray(depth_buffer, np.float64)
    z = far * near / (far - (far - near) * d)
    z[d >= 1.0] = np.nan
    return z.astype(np.float32)


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer's directional light: direction towards the light, RGB colour, and shading coefficients."""

    direction: tuple[float, float, float]
    color: tuple[float, float, float]
    distance: float
    ambient: float
    diffuse: float
    specular: float

    @classmethod
    def sample(cls, spec: dict, rng: np.random.Generator) -> Lighting:
        """Draw a light from the rig's "lighting" ranges."""
        el = np.deg2rad(rng.uniform(*spec["elevation_deg"]))
        az = np.deg2rad(rng.uniform(*spec["azimuth_deg"]))
        direction = (np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el))
        color = rng.uniform(*spec["color"], size=3)
        r = lambda x: round(float(x), 4)  # noqa: E731
        return cls(
            tuple(r(x) for x in direction),
            tuple(r(x) for x in color),
            r(spec["light_distance"]),
            r(rng.uniform(*spec["ambient"])),
            r(rng.uniform(*spec["diffuse"])),
            r(rng.uniform(*spec["specular"])),
        )

    def to_dict(self) -> dict:
        return asdict(self)


def render(
    client: int,
    camera: Camera,
    light: Lighting,
    near: float,
    far: float,
    shadows: bool = False,
    segmentation: bool = True,
    shift: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Render one camera: RGB (H, W, 3) uint8, z-depth (H, W) float32 metres (NaN: background),
    and the raw pybullet segmentation (H, W) int32 (body id, -1 background) or None. `shift`: principal-point
    offset (px) from TinyRenderer's natural one (rig.principal_shift)."""
    flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
    _, _, rgba, depth, seg = p.getCameraImage(
        camera.width,
        camera.height,
        view_matrix(camera),
        projection_matrix(camera, near, far, shift),
        lightDirection=list(light.direction),
        lightColor=list(light.color),
        lightDistance=light.distance,
        shadow=int(shadows),
        lightAmbientCoeff=light.ambient,
        lightDiffuseCoeff=light.diffuse,
        lightSpecularCoeff=light.specular,
        renderer=p.ER_TINY_RENDERER,
        flags=flags,
        physicsClientId=client,
    )
    h, w = camera.height, camera.width
    rgb = np.asarray(rgba, np.uint8).reshape(h, w, 4)[..., :3].copy()
    z = buffer_to_depth(np.asarray(depth, np.float32).reshape(h, w), near, far)
    seg_out = np.asarray(seg, np.int32).reshape(h, w) if segmentation else None
    return rgb, z, seg_out

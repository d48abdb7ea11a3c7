"""Source-pose refinement: small calibration errors of the source poses, corrected from the source images.

A robot knows its camera poses to a few millimetres and a few tenths of a degree (kinematics, hand-eye
calibration). Between two views 7 cm apart, 0.3 degrees of error moves a point 1.6 px off its epipolar line and the
triangulated surface by centimetres, which the network cannot undo. The images themselves fix most of it:

- SIFT features of every source view (at the model's image size, undistorted), matched between every pair of views
  (Lowe's ratio test), kept where they lie near their epipolar lines under the given poses (3 sigma of the prior's
  rotation, at least `GATE_PX`);
- each view's correction (a rotation vector and a translation in its own frame) minimises the matches' Sampson
  distances (the first-order epipolar error, px) under a Gaussian prior of the expected calibration error
  (`PosePrior`), which also fixes what the images cannot see (the common motion of all views, the baselines' scale);
- two robust passes: soft-L1 beyond 0.9 px from the given poses, then Cauchy on the matches within 3 robust
  standard deviations of the first fit, at that scale;
- with the table plane in the prior (`PosePrior.table_plane_world`), the second pass also takes the transfer
  errors through the plane's homography (px, both image axes, at their own robust scale) of the matches that lie
  on it: within the epipolar gate under the given poses, and within 3 robust standard deviations under the first
  fit's (whose relative poses are right, so low objects stand out). A plane at a known place fixes the
  baselines' scale and the directions a flat scene leaves weak, which the epipolar geometry leaves to the prior.

Bounded: at most `MAX_FEATURES` features per view, V (V - 1) / 2 pairs of V <= max views, `MAX_EVALUATIONS` residual
evaluations per pass, and the request's deadline checked between the stages. A view with fewer than
`MIN_VIEW_MATCHES` matches keeps its given pose. Every given pose is kept where they fit the matches within
`CONSISTENT_RATIO` times the fit's residual (the images cannot tell them from the fit's, and the fit would only add
its own bias: 0.05-0.25 degrees on simulated views from exact poses). The second pass's fit is used unless one of
its corrections goes beyond `MAX_PRIOR_SIGMAS` of the prior (the Cauchy pass can run off along a direction the
matches barely constrain), then the first pass's; where both do, every given pose is kept (a wrong fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from occupancy.camera import Camera
from occupancy.deadline import NO_DEADLINE, Deadline
from occupancy.model.network import SourceViews
from occupancy_client.protocol import (
    DEFAULT_POSE_SIGMA_DEG,
    DEFAULT_POSE_SIGMA_M,
    MAX_POSE_SIGMA_DEG,
    MAX_POSE_SIGMA_M,
    MIN_POSE_SIGMA_DEG,
    MIN_POSE_SIGMA_M,
)

MAX_FEATURES = 1000  # SIFT features per view
SIFT_CONTRAST_THRESHOLD = 0.02  # OpenCV's default 0.04 finds a third as many on a 384 x 216 table scene
RATIO_TEST = 0.8
NEIGHBOURS = 3  # each view is matched with the views of its 3 nearest camera centres (all pairs up to 4 views)
MAX_PAIR_MATCHES = 200  # the matches of the lowest distance ratios, per pair
GATE_PX = 4.0  # least Sampson distance under the given poses a match may have (else 3 sigma of the rotation, in px)
MIN_PAIR_MATCHES = 15
MIN_VIEW_MATCHES = 30
MAX_EVALUATIONS = 30  # residual evaluations per pass; the Jacobian (forward differences) once per iteration
FIRST_SCALE_PX = 0.3  # the first pass's scale of the Sampson distances; soft-L1 beyond 3 of them
MIN_SCALE_PX = 0.05  # floor of the second pass's robust scale
MAX_PRIOR_SIGMAS = 4.0
CONSISTENT_RATIO = 3.0  # given poses whose residual is within 3x the fit's are kept (exact poses: 1.4-1.8x)


@dataclass(frozen=True)
class PosePrior:
    """The expected calibration error of every source pose: the RMS size of its position error (m) and of its
    rotation error (degrees), per view (the prior's standard deviation per axis is these over sqrt 3); ValueError
    outside [MIN_POSE_SIGMA_M, MAX_POSE_SIGMA_M] and [MIN_POSE_SIGMA_DEG, MAX_POSE_SIGMA_DEG]. table_plane_world:
    the table top the views see, the world plane n . X = d as (n_x, n_y, n_z, d) with n unit, or None."""

    position_m: float = DEFAULT_POSE_SIGMA_M
    rotation_deg: float = DEFAULT_POSE_SIGMA_DEG
    table_plane_world: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        for name, value, bottom, top in (
            ("position_m", self.position_m, MIN_POSE_SIGMA_M, MAX_POSE_SIGMA_M),
            ("rotation_deg", self.rotation_deg, MIN_POSE_SIGMA_DEG, MAX_POSE_SIGMA_DEG),
        ):
            if not (np.isfinite(value) and bottom <= value <= top):
                raise ValueError(f"PosePrior.{name}: must be in [{bottom:g}, {top:g}], got {value!r}")
        if self.table_plane_world is not None:
            plane = np.asarray(self.table_plane_world, dtype=np.float64)
            if plane.shape != (4,) or not np.all(np.isfinite(plane)) or abs(np.linalg.norm(plane[:3]) - 1) > 1e-6:
                raise ValueError(
                    f"PosePrior.table_plane_world: must be (n_x, n_y, n_z, d) with a unit normal n, got {plane}"
                )


@dataclass
class PoseRefinement:
    """What the refinement did, per source view.

    T_given_refined: (4, 4) rigid corrections in each camera's frame: refined T_world_cam = given T_world_cam @ it
    (identity where the view kept its pose); matches: the inlier matches each view takes part in; refined: whether
    the view's pose moved; residual_px: robust standard deviation of the inliers' Sampson distances after the fit
    (px at the model's image size, NaN without a fit); given_residual_px: the same under the given poses; status:
    "refined", "consistent" (the given poses fit within CONSISTENT_RATIO of the fit: kept), "too_few_matches" (no
    view had enough) or "rejected" (a correction beyond MAX_PRIOR_SIGMAS of the prior in both passes: every given
    pose kept); plane_matches: with a table plane in the prior, the inlier matches of each view on it (None
    without one)."""

    T_given_refined: list[np.ndarray]
    matches: list[int]
    refined: list[bool]
    residual_px: float
    given_residual_px: float
    status: str
    plane_matches: list[int] | None = None

    def apply(self, cameras: list[Camera]) -> list[Camera]:
        """`cameras` (any size or distortion: the corrections are rigid, in each camera's frame) with their poses
        refined."""
        return [c.perturbed(T) for c, T in zip(cameras, self.T_given_refined, strict=True)]


def _gray_uint8(image_rgb: np.ndarray) -> np.ndarray:
    image = np.asarray(image_rgb)
    if image.dtype != np.uint8:  # float in [0, 1]
        image = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverses of rigid transforms (..., 4, 4)."""
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ab,...b->...a", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_poses(T_world_cam: np.ndarray, pairs_i: np.ndarray, pairs_j: np.ndarray) -> np.ndarray:
    """T_j_i (P, 4, 4): camera i's frame in camera j's, for the pairs (pairs_i, pairs_j) (P,) of poses (V, 4, 4)."""
    return _rigid_inverse(T_world_cam[pairs_j]) @ T_world_cam[pairs_i]


def fundamental_matrices(
    K_inv: np.ndarray, T_world_cam: np.ndarray, pairs_i: np.ndarray, pairs_j: np.ndarray
) -> np.ndarray:
    """F (P, 3, 3) with x_j^T F x_i = 0 for pixels x_i of camera i and x_j of camera j seeing the same point, for
    the pairs (pairs_i, pairs_j) (P,) of cameras with inverse intrinsics K_inv (V, 3, 3) and poses (V, 4, 4)."""
    T_j_i = relative_poses(T_world_cam, pairs_i, pairs_j)
    t = T_j_i[:, :3, 3]
    skew = np.zeros((len(t), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    return np.swapaxes(K_inv[pairs_j], -1, -2) @ skew @ T_j_i[:, :3, :3] @ K_inv[pairs_i]


def plane_homographies(
    K: np.ndarray, K_inv: np.ndarray, T_world_cam: np.ndarray, pairs_i: np.ndarray, pairs_j: np.ndarray, plane
) -> np.ndarray:
    """H (P, 3, 3) with x_j ~ H x_i for pixels x_i of camera i and x_j of camera j seeing one point of the world
    plane n . X = d (`plane` (n_x, n_y, n_z, d), n unit), for the pairs (pairs_i, pairs_j) (P,) of cameras with
    intrinsics K, K_inv (V, 3, 3) and poses (V, 4, 4)."""
    n, d = np.asarray(plane[:3], np.float64), float(plane[3])
    T_j_i = relative_poses(T_world_cam, pairs_i, pairs_j)
    R_world_i = T_world_cam[pairs_i, :3, :3]
    n_i = np.einsum("pab,a->pb", R_world_i, n)  # the normal in camera i's frame
    d_i = d - T_world_cam[pairs_i, :3, 3] @ n  # n_i . X_i = d_i for the plane's points X_i in camera i's frame
    M = T_j_i[:, :3, :3] + T_j_i[:, :3, 3, None] * (n_i / d_i[:, None])[:, None, :]
    return K[pairs_j] @ M @ K_inv[pairs_i]


def transfer_errors(H: np.ndarray, x_i: np.ndarray, x_j: np.ndarray) -> np.ndarray:
    """(N, 2) px: x_j minus H x_i, for homogeneous pixel pairs x_i, x_j (N, 3), one H (N, 3, 3) each."""
    y = np.einsum("nab,nb->na", H, x_i)
    return x_j[:, :2] - y[:, :2] / y[:, 2:3]


def sampson_distance(F: np.ndarray, x_i: np.ndarray, x_j: np.ndarray) -> np.ndarray:
    """Signed Sampson distances (N,) in px of homogeneous pixel pairs x_i, x_j (N, 3), one F (N, 3, 3) each."""
    Fx = np.einsum("nab,nb->na", F, x_i)
    Ftx = np.einsum("nba,nb->na", F, x_j)
    num = (x_j * Fx).sum(axis=1)
    return num / np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2 + 1e-18)


@dataclass
class _Matches:
    """Every pair's matches, stacked: pairs (P, 2) view indices; pair (M,) index into pairs; x_i, x_j (M, 3)
    homogeneous pixels in the pair's first and second view."""

    pairs: np.ndarray
    pair: np.ndarray
    x_i: np.ndarray
    x_j: np.ndarray
    planar: np.ndarray | None = None  # (M,) bool: the match lies on the table plane (None: no plane given)

    def subset(self, keep: np.ndarray) -> _Matches:
        planar = None if self.planar is None else self.planar[keep]
        return _Matches(self.pairs, self.pair[keep], self.x_i[keep], self.x_j[keep], planar)

    def with_planar(self, planar: np.ndarray) -> _Matches:
        return _Matches(self.pairs, self.pair, self.x_i, self.x_j, planar)

    def per_view(self, n_views: int) -> np.ndarray:
        per_pair = np.bincount(self.pair, minlength=len(self.pairs))
        return np.bincount(self.pairs.ravel(), np.repeat(per_pair, 2), minlength=n_views).astype(int)

    def distances(self, K_inv: np.ndarray, T_world_cam: np.ndarray, rows: np.ndarray | slice = slice(None)):
        """Sampson distances (px) of the matches `rows` under the poses T_world_cam (V, 4, 4)."""
        F = fundamental_matrices(K_inv, T_world_cam, self.pairs[:, 0], self.pairs[:, 1])
        return sampson_distance(F[self.pair[rows]], self.x_i[rows], self.x_j[rows])

    def transfers(self, K: np.ndarray, K_inv: np.ndarray, T_world_cam: np.ndarray, plane, rows: np.ndarray):
        """Transfer errors (len(rows), 2) px of the matches `rows` through the plane's homographies."""
        H = plane_homographies(K, K_inv, T_world_cam, self.pairs[:, 0], self.pairs[:, 1], plane)
        return transfer_errors(H[self.pair[rows]], self.x_i[rows], self.x_j[rows])


def _match(cameras: list[Camera], grays: list[np.ndarray], prior: PosePrior, deadline: Deadline) -> _Matches:
    sift = cv2.SIFT_create(nfeatures=MAX_FEATURES, contrastThreshold=SIFT_CONTRAST_THRESHOLD)
    features = [sift.detectAndCompute(g, None) for g in grays]
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    K_inv = np.stack([np.linalg.inv(c.K) for c in cameras])
    T_world_cam = np.stack([c.T_world_cam for c in cameras])
    centres = T_world_cam[:, :3, 3]
    distance = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    nearest = np.argsort(distance, axis=1)[:, :NEIGHBOURS]
    pairs, pair_idx, xs_i, xs_j = [], [], [], []
    for i in range(len(cameras)):
        for j in range(i + 1, len(cameras)):
            if j not in nearest[i] and i not in nearest[j]:
                continue
            deadline.check("pose_refinement")
            (kp_i, desc_i), (kp_j, desc_j) = features[i], features[j]
            if desc_i is None or desc_j is None or len(kp_i) < 2 or len(kp_j) < 2:
                continue
            pairs_of_two = [m for m in matcher.knnMatch(desc_i, desc_j, k=2) if len(m) == 2]
            ratios = [(a.distance / max(b.distance, 1e-9), a) for a, b in pairs_of_two]
            good = [m for r, m in sorted(ratios, key=lambda rm: rm[0]) if r < RATIO_TEST][:MAX_PAIR_MATCHES]
            if len(good) < MIN_PAIR_MATCHES:
                continue
            x_i = np.c_[np.array([kp_i[m.queryIdx].pt for m in good]), np.ones(len(good))]
            x_j = np.c_[np.array([kp_j[m.trainIdx].pt for m in good]), np.ones(len(good))]
            F = fundamental_matrices(K_inv, T_world_cam, np.array([i]), np.array([j]))
            focal_px = max(cameras[i].K[0, 0], cameras[j].K[0, 0])
            gate_px = max(GATE_PX, 3.0 * np.deg2rad(prior.rotation_deg) * focal_px)
            near = np.abs(sampson_distance(np.repeat(F, len(good), axis=0), x_i, x_j)) < gate_px
            if near.sum() < MIN_PAIR_MATCHES:
                continue
            pair_idx.append(np.full(int(near.sum()), len(pairs)))
            pairs.append((i, j))
            xs_i.append(x_i[near])
            xs_j.append(x_j[near])
    if not pairs:
        return _Matches(np.zeros((0, 2), dtype=int), np.zeros(0, dtype=int), np.zeros((0, 3)), np.zeros((0, 3)))
    return _Matches(np.array(pairs), np.concatenate(pair_idx), np.concatenate(xs_i), np.concatenate(xs_j))


def _table_matches(
    cameras: list[Camera], matches: _Matches, prior: PosePrior, T_fitted: np.ndarray
) -> tuple[_Matches, float]:
    """`matches` with `planar` set, and the robust scale (px) of their transfer errors: the matches whose transfer
    through the table plane lands within the prior's gate under the given poses (3 sigma of its rotation in px, at
    least GATE_PX) and within 3 robust standard deviations of the others under the epipolar fit's poses T_fitted
    (V, 4, 4), where the views' relative poses are right and the low objects stand out."""
    K = np.stack([c.K for c in cameras])
    K_inv = np.linalg.inv(K)
    T_given = np.stack([c.T_world_cam for c in cameras])
    every = np.arange(len(matches.pair))
    plane = prior.table_plane_world
    focal_px = K[matches.pairs[matches.pair], 0, 0].max(axis=1)
    gate_px = np.maximum(GATE_PX, 3.0 * np.deg2rad(prior.rotation_deg) * focal_px)
    candidates = np.linalg.norm(matches.transfers(K, K_inv, T_given, plane, every), axis=1) < gate_px
    if not candidates.any():
        return matches.with_planar(candidates), FIRST_SCALE_PX
    fitted = np.abs(matches.transfers(K, K_inv, T_fitted, plane, every)).max(axis=1)
    scale = max(1.4826 * float(np.median(fitted[candidates])), MIN_SCALE_PX)
    return matches.with_planar(candidates & (fitted < 3.0 * scale)), scale


class _Problem:
    """The least-squares problem of the free views' corrections x (6 per free view: rotation vector, translation
    in m): residuals = [Sampson distances / scale_px, the planar matches' transfer errors / transfer_scale_px,
    x / prior sigma], with a forward-difference Jacobian that re-evaluates only the matches of the pairs each view
    takes part in."""

    STEP = 1e-6

    def __init__(
        self,
        cameras: list[Camera],
        matches: _Matches,
        free: list[int],
        prior: PosePrior,
        scale_px: float,
        transfer_scale_px: float,
    ):
        self.K = np.stack([c.K for c in cameras])
        self.K_inv = np.linalg.inv(self.K)
        self.T_given = np.stack([c.T_world_cam for c in cameras])
        self.matches, self.free, self.scale_px, self.transfer_scale_px = matches, free, scale_px, transfer_scale_px
        self.plane = prior.table_plane_world
        per_axis = np.r_[np.full(3, np.deg2rad(prior.rotation_deg)), np.full(3, prior.position_m)] / np.sqrt(3.0)
        self.sigma = np.tile(per_axis, len(free))
        in_pair = matches.pairs[matches.pair]  # (M, 2)
        self.rows = [np.flatnonzero((in_pair == v).any(axis=1)) for v in free]
        planar = matches.planar if self.plane is not None and matches.planar is not None else np.zeros(0, bool)
        self.planar = np.flatnonzero(planar)  # the matches with transfer terms
        self.planar_rows = [np.flatnonzero((in_pair[self.planar] == v).any(axis=1)) for v in free]

    def corrections(self, x: np.ndarray) -> np.ndarray:
        out = np.tile(np.eye(4), (len(self.T_given), 1, 1))
        rv = x.reshape(-1, 6)
        out[self.free, :3, :3] = Rotation.from_rotvec(rv[:, :3]).as_matrix()
        out[self.free, :3, 3] = rv[:, 3:]
        return out

    def distances(self, x: np.ndarray, rows=slice(None)) -> np.ndarray:
        return self.matches.distances(self.K_inv, self.T_given @ self.corrections(x), rows)

    def transfers(self, x: np.ndarray, planar_rows=slice(None)) -> np.ndarray:
        """Transfer errors through the table plane, flattened (2 per planar match of `planar_rows`), px."""
        rows = self.planar[planar_rows]
        if not len(rows):
            return np.zeros(0)
        T = self.T_given @ self.corrections(x)
        return self.matches.transfers(self.K, self.K_inv, T, self.plane, rows).ravel()

    def image_residuals(self, x: np.ndarray) -> np.ndarray:
        """Every Sampson distance and transfer error component under the corrections x, px."""
        return np.concatenate([self.distances(x), self.transfers(x)])

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate(
            [self.distances(x) / self.scale_px, self.transfers(x) / self.transfer_scale_px, x / self.sigma]
        )

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        m, q = len(self.matches.pair), 2 * len(self.planar)
        J = np.zeros((m + q + len(x), len(x)))
        for k, (rows, planar_rows) in enumerate(zip(self.rows, self.planar_rows, strict=True)):
            base = self.distances(x, rows)
            base_transfer = self.transfers(x, planar_rows)
            transfer_rows = m + (2 * planar_rows[:, None] + np.arange(2)).ravel()
            for p in range(6):
                col = 6 * k + p
                x_step = x.copy()
                x_step[col] += self.STEP
                J[rows, col] = (self.distances(x_step, rows) - base) / (self.STEP * self.scale_px)
                if len(planar_rows):
                    diff = self.transfers(x_step, planar_rows) - base_transfer
                    J[transfer_rows, col] = diff / (self.STEP * self.transfer_scale_px)
        J[m + q + np.arange(len(x)), np.arange(len(x))] = 1.0 / self.sigma
        return J

    def solve(self, x0: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
        return least_squares(
            self.residuals, x0, jac=self.jacobian, loss=loss, f_scale=f_scale, max_nfev=MAX_EVALUATIONS
        ).x


def refine_source_poses(
    cameras: list[Camera],
    images_rgb: list[np.ndarray],
    prior: PosePrior = PosePrior(),
    deadline: Deadline = NO_DEADLINE,
) -> PoseRefinement:
    """Refine the poses of undistorted `cameras` from their images (RGB (H, W, 3), uint8 or float in [0, 1], at
    each camera's size); see the module docstring."""
    n = len(cameras)
    identity = [np.eye(4) for _ in range(n)]
    if n < 2:
        return PoseRefinement(identity, [0] * n, [False] * n, float("nan"), float("nan"), "too_few_matches")
    matches = _match(cameras, [_gray_uint8(im) for im in images_rgb], prior, deadline)
    counts = matches.per_view(n)
    free = [v for v in range(n) if counts[v] >= MIN_VIEW_MATCHES]
    if not free:
        return PoseRefinement(identity, counts.tolist(), [False] * n, float("nan"), float("nan"), "too_few_matches")
    deadline.check("pose_refinement")
    first = _Problem(cameras, matches, free, prior, FIRST_SCALE_PX, FIRST_SCALE_PX)  # epipolar terms only
    x_first = first.solve(np.zeros(6 * len(free)), "soft_l1", 3.0)
    d = np.abs(first.distances(x_first))
    scale = max(1.4826 * float(np.median(d)), MIN_SCALE_PX)
    keep = d < 3.0 * scale
    transfer_scale = FIRST_SCALE_PX
    if prior.table_plane_world is not None:
        matches, transfer_scale = _table_matches(cameras, matches, prior, first.T_given @ first.corrections(x_first))
    deadline.check("pose_refinement")
    second = _Problem(cameras, matches.subset(keep), free, prior, scale, transfer_scale)
    x_second = second.solve(x_first, "cauchy", 1.0)
    if prior.table_plane_world is not None:  # the table's matches again, under poses whose baselines it has scaled
        deadline.check("pose_refinement")
        T_second = second.T_given @ second.corrections(x_second)
        matches, transfer_scale = _table_matches(cameras, matches, prior, T_second)
        second = _Problem(cameras, matches.subset(keep), free, prior, scale, transfer_scale)
        x_second = second.solve(x_second, "cauchy", 1.0)
    # the second pass's fit, else the first's where the second ran beyond the prior's bound
    x = next((x for x in (x_second, x_first) if np.all(np.abs(x) <= MAX_PRIOR_SIGMAS * second.sigma)), None)
    counts = second.matches.per_view(n).tolist()
    on_plane = None
    if second.matches.planar is not None:
        on_plane = second.matches.subset(second.matches.planar).per_view(n).tolist()
    unmoved = [False] * n
    given_px = 1.4826 * float(np.median(np.abs(second.image_residuals(np.zeros_like(x_first)))))
    if x is None:
        residual_px = 1.4826 * float(np.median(np.abs(second.image_residuals(x_second))))
        return PoseRefinement(identity, counts, unmoved, residual_px, given_px, "rejected", on_plane)
    residual_px = 1.4826 * float(np.median(np.abs(second.image_residuals(x))))
    if given_px <= CONSISTENT_RATIO * residual_px:
        return PoseRefinement(identity, counts, unmoved, residual_px, given_px, "consistent", on_plane)
    refined = [v in free for v in range(n)]
    return PoseRefinement(list(second.corrections(x)), counts, refined, residual_px, given_px, "refined", on_plane)


def refine_views(
    views: SourceViews, prior: PosePrior, deadline: Deadline = NO_DEADLINE
) -> tuple[SourceViews, PoseRefinement]:
    """`views` with their poses refined from their own images, and what the refinement did."""
    images = [im.permute(1, 2, 0).cpu().numpy() for im in views.images]
    refinement = refine_source_poses(views.cameras, images, prior, deadline)
    return views.with_cameras(refinement.apply(views.cameras)), refinement

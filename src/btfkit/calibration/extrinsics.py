"""Camera poses in the dome frame from board views shared by the cameras.

The board is placed on the sample holder in several poses (frames); every
camera that sees it detects its corners.  Frame ``reference`` is the board
in its reference placement (:func:`.board.board_to_sample_reference`): that
placement *defines* the dome (sample) frame, so no gauge is left free.

Unknowns: each camera's intrinsics θ_c (its distortion model fixed by the
intrinsics step) and pose (R_c, t_c: dome → camera), each non-reference
frame's board pose (R_f, t_f: board → dome).  The bundle adjustment
(Triggs et al., "Bundle adjustment — a modern synthesis", 2000) minimises

    Σ_obs |π(R_c (R_f X + t_f) + t_c; θ_c) − q|² / σ_c²  +  Σ_c |L_c (θ_c − θ̂_c)|²

where the second term is the intrinsics step's result as a Gaussian prior
(L_cᵀL_c = Σ_θc⁻¹), so that board views of the dome refine the intrinsics
without forgetting what the dedicated views measured.  σ_c is re-estimated
from the dome residuals of each camera.  Initialisation (``init``):
"chained", ``cv2.solvePnP`` of every view with the prior intrinsics, chained
from the reference frame through shared frames (breadth first); or
"multiview", ``cv2.calibrateMultiviewExtended`` on the complete views.  Both
reach the same minimum on the simulated dome (docs/calibration.md, "Dome
initialisation"); the chained start is cheaper and the default.  The covariance of the solution is
(JᵀJ)⁻¹ of the whitened problem; it is propagated to the pixel positions of
the sample's texel grid in each camera (what processing relies on), and to
the camera's centre (mm) and orientation (degrees).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from ..config import BoardConfig
from ..errors import DataError, FitError
from ..geometry import PinholeCamera, SampleGrid
from .board import board_corner_points, board_to_sample_reference
from .detect import BoardDetection
from .intrinsics import DISTORTION_MODELS, IntrinsicsResult

__all__ = ["INITIALISATIONS", "CameraPoseResult", "DomeResult", "calibrate_dome", "texel_grid_points", "pose_difference"]


@dataclass
class CameraPoseResult:
    """One camera of a dome calibration and its uncertainty.

    covariance: of (fx fy cx cy dist[free], rvec, tvec) in that order;
    projection_sigma_*: 1-σ worst-direction pixel uncertainty of the texel
    grid; centre_sigma_mm / rotation_sigma_deg: RMS-over-axes 1-σ of the
    camera centre and of its orientation."""

    id: str
    camera: PinholeCamera
    model: str
    covariance: np.ndarray
    sigma_px: float
    rms_px: float
    n_frames: int
    n_points: int
    projection_sigma_rms_px: float
    projection_sigma_max_px: float
    centre_sigma_mm: float
    rotation_sigma_deg: float

    def parameters(self) -> np.ndarray:
        """The parameter vector that ``covariance`` describes: (fx fy cx cy
        dist[free]) when the intrinsics were refined, then rvec, tvec."""
        pose = np.concatenate([cv2.Rodrigues(self.camera.R)[0].ravel(), self.camera.t])
        if self.covariance.shape[0] == 6:
            return pose
        return np.concatenate([_theta(self.camera.K, self.camera.dist, DISTORTION_MODELS[self.model][0]), pose])

    def projection_covariance(self, points) -> np.ndarray:
        """Σ_q (n, 2, 2) of the pixels where this camera projects the dome-frame
        points (n, 3): J Σ Jᵀ with J = ∂q/∂(parameters) by central differences."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        nth = self.covariance.shape[0] - 6
        free = DISTORTION_MODELS[self.model][0]
        theta = _theta(self.camera.K, self.camera.dist, free)
        J = _numeric_jacobian(lambda p: _project_with(p, nth, free, theta, pts), self.parameters())
        S = J @ self.covariance @ J.T
        idx = np.arange(len(pts))
        return np.stack([[S[2 * idx, 2 * idx], S[2 * idx, 2 * idx + 1]], [S[2 * idx + 1, 2 * idx], S[2 * idx + 1, 2 * idx + 1]]]).transpose(2, 0, 1)


@dataclass
class DomeResult:
    """cameras: the calibrated cameras; frames: board → dome of each frame;
    init: the initialisation used (:data:`INITIALISATIONS`); initial_cameras:
    its dome → camera poses (R, t); nfev: residual evaluations of the bundle
    adjustment."""

    cameras: dict[str, CameraPoseResult]
    frames: dict[int, tuple[np.ndarray, np.ndarray]]
    rms_px: float
    init: str = "chained"
    initial_cameras: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    nfev: int = 0


def texel_grid_points(grid: SampleGrid, n: int = 9) -> np.ndarray:
    """An n × n subset (n², 3) of the texel centres, corners included."""
    r = np.linspace(0, grid.rows - 1, n)
    c = np.linspace(0, grid.cols - 1, n)
    rr, cc = np.meshgrid(r, c, indexing="ij")
    x, y = grid.texel_to_xy(rr, cc)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1)


def pose_difference(R1, t1, R2, t2) -> tuple[float, float]:
    """(rotation angle in degrees, camera-centre distance in metres) between
    two world → camera poses."""
    dR = np.asarray(R1) @ np.asarray(R2).T
    ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    c1 = -np.asarray(R1).T @ np.asarray(t1)
    c2 = -np.asarray(R2).T @ np.asarray(t2)
    return float(ang), float(np.linalg.norm(c1 - c2))


def _theta(K, dist, free):
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(dist)[list(free)]])


def _K_dist(theta, free):
    K = np.array([[theta[0], 0, theta[2]], [0, theta[1], theta[3]], [0, 0, 1.0]])
    dist = np.zeros(5)
    dist[list(free)] = theta[4:]
    return K, dist


def _compose(R_c, t_c, R_f, t_f):
    return R_c @ R_f, R_c @ t_f + t_c


def _initial_poses(obs, intr, R0, t0, reference):
    """PnP of every view, chained from the reference frame (BFS)."""
    pnp = {}
    for (c, f), d in obs.items():
        ok, r, t = cv2.solvePnP(d.object_points, d.image_points, intr[c].K, intr[c].dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            pnp[(c, f)] = (cv2.Rodrigues(r)[0], t.ravel())
    cams, frames = {}, {reference: (R0, t0)}
    changed = True
    while changed:
        changed = False
        for (c, f), (Rcf, tcf) in pnp.items():
            if c not in cams and f in frames:
                Rf, tf = frames[f]
                R = Rcf @ Rf.T
                cams[c] = (R, tcf - R @ tf)
                changed = True
            elif f not in frames and c in cams:
                Rc, tc = cams[c]
                frames[f] = (Rc.T @ Rcf, Rc.T @ (tcf - tc))
                changed = True
    return cams, frames


def _initial_poses_multiview(obs, intr, cam_ids, R0, t0, reference, corners):
    """Initial poses from ``cv2.calibrateMultiviewExtended`` (OpenCV 5: PnP per
    view, pairwise ``stereoCalibrate`` over a maximum spanning tree of the
    cameras, then a robust Levenberg–Marquardt over the relative camera
    poses and the frame poses, intrinsics fixed to the prior), expressed in
    the dome frame through the reference frame.  Only complete views (every
    corner found) enter: the function needs the same number of points in
    every view, and with its (−1, −1) mark for unseen corners the pairwise
    stereo step put a camera with one partial view 40° off on the test dome.  None when it cannot run (fewer than two cameras, a camera
    without a complete view, camera 0 without a complete reference view, or
    OpenCV refuses the input)."""
    frames = sorted({f for _c, f in obs})
    order = sorted(cam_ids, key=lambda c: (c, reference) not in obs)  # camera 0 must see the reference
    n = len(corners)
    mask = np.array([[(c, f) in obs and obs[(c, f)].n == n for f in frames] for c in order], np.uint8)
    if len(order) < 2 or not mask[0, frames.index(reference)] or not mask.any(axis=1).all():
        return None
    obj_pts = [np.asarray(corners, np.float32)] * len(frames)
    img_pts = []
    for i, c in enumerate(order):
        row = []
        for j, f in enumerate(frames):
            q = np.zeros((n, 2), np.float32)
            if mask[i, j]:
                d = obs[(c, f)]
                q[d.ids] = d.image_points
            row.append(q)
        img_pts.append(row)
    sizes = [tuple(int(v) for v in intr[c].image_size) for c in order]
    Ks = [np.asarray(intr[c].K, np.float64) for c in order]
    ds = [np.asarray(intr[c].dist, np.float64).reshape(1, -1) for c in order]
    try:
        out = cv2.calibrateMultiviewExtended(
            obj_pts, img_pts, sizes, mask, np.zeros((len(order), 1), np.uint8), Ks, ds, None, None,
            flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    except cv2.error:
        return None
    _rms, _K, _d, Rs, Ts, _pairs, rvecs0, tvecs0, _err = out
    jr = frames.index(reference)
    R_r0 = cv2.Rodrigues(np.asarray(rvecs0[jr], np.float64))[0]  # reference board → camera 0
    R_c0 = R_r0 @ R0.T  # dome → camera 0
    t_c0 = np.asarray(tvecs0[jr], np.float64).ravel() - R_c0 @ t0
    cams, fr = {}, {reference: (R0, t0)}
    for i, c in enumerate(order):
        Ri = cv2.Rodrigues(np.asarray(Rs[i], np.float64))[0]  # camera 0 → camera i
        cams[c] = (Ri @ R_c0, Ri @ t_c0 + np.asarray(Ts[i], np.float64).ravel())
    for j, f in enumerate(frames):
        if f == reference or rvecs0[j] is None or np.size(rvecs0[j]) != 3:
            continue
        Rf0 = cv2.Rodrigues(np.asarray(rvecs0[j], np.float64))[0]
        fr[f] = (R_c0.T @ Rf0, R_c0.T @ (np.asarray(tvecs0[j], np.float64).ravel() - t_c0))
    if not all(np.all(np.isfinite(np.concatenate([R.ravel(), t]))) for R, t in list(cams.values()) + list(fr.values())):
        return None
    return cams, fr


#: Initialisations of the bundle adjustment (``calibrate_dome(init=…)``).
INITIALISATIONS = ("chained", "multiview")


def calibrate_dome(
    detections: dict[str, dict[int, BoardDetection]],
    intrinsics: dict[str, IntrinsicsResult],
    board: BoardConfig,
    grid: SampleGrid,
    *,
    reference: int = 0,
    refine_intrinsics: bool = True,
    init: str = "chained",
) -> DomeResult:
    """Dome calibration from board detections (views that are not ``ok`` are ignored).

    Parameters
    ----------
    detections : dict
        ``detections[camera][frame]``: a :class:`BoardDetection`.
    intrinsics : dict
        Camera → :class:`IntrinsicsResult`, the bundle adjustment's start.
    board : BoardConfig
    grid : SampleGrid
        The texel grid whose displacement the uncertainty is reported in.
    reference : int
        The frame whose board pose defines the dome frame.
    refine_intrinsics : bool
        Refine the intrinsics in the bundle adjustment.
    init : {"chained", "multiview"}
        The starting poses: PnP of each view chained from the reference frame,
        or ``cv2.calibrateMultiviewExtended`` (the chained poses where it
        cannot run: one camera, or input OpenCV refuses; ``DomeResult.init``
        says which was used).

    Returns
    -------
    DomeResult

    Raises
    ------
    DataError
        When a camera shares no frame (directly or through other cameras)
        with the reference frame.
    FitError
        When the solution is not determined.
    """
    if init not in INITIALISATIONS:
        raise DataError(f"dome calibration: unknown initialisation {init!r} (choose from {', '.join(INITIALISATIONS)})")
    obs = {(c, f): d for c, per in detections.items() for f, d in per.items() if d is not None and d.ok}
    cam_ids = [c for c in detections]
    for c in cam_ids:
        if c not in intrinsics:
            raise DataError(f"camera {c}: no intrinsics given")
    R0, t0 = board_to_sample_reference(board)
    init_c, init_f = _initial_poses(obs, intrinsics, R0, t0, reference)
    missing = [c for c in cam_ids if c not in init_c]
    if missing:
        raise DataError(f"camera(s) {', '.join(missing)}: share no board view with the reference frame {reference}")
    used = "chained"
    if init == "multiview":
        mv = _initial_poses_multiview(obs, intrinsics, cam_ids, R0, t0, reference, board_corner_points(board))
        if mv is not None and set(mv[1]) >= set(init_f):
            init_c, init_f, used = mv[0], mv[1], "multiview"
    obs = {k: d for k, d in obs.items() if k[1] in init_f}
    layout = _DomeLayout.of(cam_ids, sorted(f for f in init_f if f != reference), reference,
                            {c: intrinsics[c].model for c in cam_ids}, refine_intrinsics)
    problem = _DomeProblem(layout, obs, intrinsics, R0, t0)
    x, J, nfev = problem.solve(problem.pack(init_c, init_f))
    cov = problem.covariance(x, J)
    pts = texel_grid_points(grid)
    res = problem.residuals_px(x)
    cams = {c: problem.camera_result(x, cov, c, res[c], pts) for c in cam_ids}
    frames = {reference: (R0, t0)}
    for f in layout.frame_ids:
        frames[f] = problem.frame_pose(x, f)
    allr = np.concatenate([res[c] for c in cam_ids]).reshape(-1, 2)
    return DomeResult(cams, frames, float(np.sqrt(np.mean(np.sum(allr**2, axis=1)))), init=used,
                      initial_cameras={c: init_c[c] for c in cam_ids}, nfev=int(nfev))


@dataclass(frozen=True)
class _DomeLayout:
    """Where each unknown lives in the parameter vector: per camera its intrinsics θ_c (``nth[c]``
    values, none when they are held) then its pose (6), then each non-reference frame's board pose (6)."""

    cam_ids: list[str]
    frame_ids: list[int]
    reference: int
    free: dict[str, list[int]]  # the distortion coefficients each camera's model frees
    nth: dict[str, int]  # how many intrinsics each camera refines (0: held at the prior)
    off: dict[str, int]  # camera → offset of its block
    foff: dict[int, int]  # frame → offset of its pose
    size: int

    @classmethod
    def of(cls, cam_ids, frame_ids, reference, models, refine_intrinsics) -> "_DomeLayout":
        free = {c: DISTORTION_MODELS[models[c]][0] for c in cam_ids}
        nth = {c: (4 + len(free[c])) if refine_intrinsics else 0 for c in cam_ids}
        off, pos = {}, 0
        for c in cam_ids:
            off[c] = pos
            pos += nth[c] + 6
        foff = {}
        for f in frame_ids:
            foff[f] = pos
            pos += 6
        return cls(list(cam_ids), list(frame_ids), reference, free, nth, off, foff, pos)

    def theta(self, c: str) -> slice:
        return slice(self.off[c], self.off[c] + self.nth[c])

    def pose(self, c: str) -> slice:
        return slice(self.off[c] + self.nth[c], self.off[c] + self.nth[c] + 6)

    def camera(self, c: str) -> slice:
        """θ_c and the pose together (the block of the covariance a camera's result carries)."""
        return slice(self.off[c], self.off[c] + self.nth[c] + 6)

    def frame(self, f: int) -> slice:
        return slice(self.foff[f], self.foff[f] + 6)


class _DomeProblem:
    """The bundle adjustment of the module doc: whitened residuals, their analytic Jacobian, the
    two-stage solve (re-estimating each σ_c between) and the uncertainty of the solution."""

    def __init__(self, layout: _DomeLayout, obs, intrinsics: dict[str, IntrinsicsResult], R0, t0):
        self.L, self.obs, self.intrinsics, self.R0, self.t0 = layout, obs, intrinsics, R0, t0
        self.keys = sorted(obs)
        self.theta0 = {c: _theta(intrinsics[c].K, intrinsics[c].dist, layout.free[c]) for c in layout.cam_ids}
        self.prior_L = {c: np.linalg.cholesky(np.linalg.inv(intrinsics[c].covariance)).T
                        for c in layout.cam_ids if layout.nth[c]}
        self.sigma = {c: max(intrinsics[c].sigma_px, 1e-3) for c in layout.cam_ids}

    # -- parameters ---------------------------------------------------------------------------------
    def pack(self, init_c, init_f) -> np.ndarray:
        L = self.L
        x0 = np.zeros(L.size)
        for c in L.cam_ids:
            if L.nth[c]:
                x0[L.theta(c)] = self.theta0[c]
            R, t = init_c[c]
            x0[L.pose(c)] = np.concatenate([cv2.Rodrigues(R)[0].ravel(), t])
        for f in L.frame_ids:
            R, t = init_f[f]
            x0[L.frame(f)] = np.concatenate([cv2.Rodrigues(R)[0].ravel(), t])
        return x0

    def unpack_cam(self, x, c):
        th = x[self.L.theta(c)] if self.L.nth[c] else self.theta0[c]
        K, dist = _K_dist(th, self.L.free[c])
        p = x[self.L.pose(c)]
        return K, dist, cv2.Rodrigues(p[:3])[0], p[3:]

    def frame_pose(self, x, f):
        if f == self.L.reference:
            return self.R0, self.t0
        p = x[self.L.frame(f)]
        return cv2.Rodrigues(p[:3])[0], p[3:]

    # -- residuals and Jacobian ---------------------------------------------------------------------
    def image_residuals(self, x) -> list[np.ndarray]:
        out = []
        for c, f in self.keys:
            d = self.obs[(c, f)]
            K, dist, Rc, tc = self.unpack_cam(x, c)
            R, t = _compose(Rc, tc, *self.frame_pose(x, f))
            q = cv2.projectPoints(d.object_points.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], t, K, dist)[0].reshape(-1, 2)
            out.append(((q - d.image_points) / self.sigma[c]).ravel())
        return out

    def residuals(self, x) -> np.ndarray:
        r = self.image_residuals(x)
        for c in self.prior_L:
            r.append(self.prior_L[c] @ (x[self.L.theta(c)] - self.theta0[c]))
        return np.concatenate(r)

    def residuals_px(self, x) -> dict[str, np.ndarray]:
        """Each camera's image residuals in pixels (not whitened), all its views."""
        res = self.image_residuals(x)
        return {c: np.concatenate([r * self.sigma[c] for (cc, _f), r in zip(self.keys, res) if cc == c])
                for c in self.L.cam_ids}

    def _observation_blocks(self, x, c, f) -> list[tuple[int, np.ndarray]]:
        """(first column, block) of the whitened ∂q/∂x of view (c, f): the board → camera pose is the
        composition (cv2.composeRT) of frame and camera poses, and cv2.projectPoints gives
        ∂q/∂(pose, intrinsics) of the composite."""
        L, d = self.L, self.obs[(c, f)]
        K, dist, _Rc, _tc = self.unpack_cam(x, c)
        pc = x[L.pose(c)]
        if f == L.reference:
            rf, tf = cv2.Rodrigues(self.R0)[0], self.t0.reshape(3, 1)
        else:
            pf = x[L.frame(f)]
            rf, tf = pf[:3].reshape(3, 1), pf[3:].reshape(3, 1)
        r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(
            rf, tf, pc[:3].reshape(3, 1), pc[3:].reshape(3, 1))
        _, jac = cv2.projectPoints(d.object_points.reshape(-1, 1, 3), r3, t3, K, dist)
        jac = jac / self.sigma[c]
        dq_pose = jac[:, :6]
        blocks = [(L.pose(c).start, dq_pose @ np.block([[dr3dr2, dr3dt2], [dt3dr2, dt3dt2]]))]
        if L.nth[c]:
            blocks.append((L.off[c], jac[:, [6, 7, 8, 9] + [10 + i for i in L.free[c]]]))
        if f != L.reference:
            blocks.append((L.foff[f], dq_pose @ np.block([[dr3dr1, dr3dt1], [dt3dr1, dt3dt1]])))
        return blocks

    def jacobian(self, x) -> np.ndarray:
        rows, cols, vals = [], [], []

        def put(row, c0, B):
            rr, cc = np.meshgrid(np.arange(row, row + B.shape[0]), np.arange(c0, c0 + B.shape[1]), indexing="ij")
            rows.append(rr.ravel()), cols.append(cc.ravel()), vals.append(B.ravel())

        row = 0
        for c, f in self.keys:
            blocks = self._observation_blocks(x, c, f)
            for c0, B in blocks:
                put(row, c0, B)
            row += blocks[0][1].shape[0]
        for c, P in self.prior_L.items():
            put(row, self.L.off[c], P)
            row += self.L.nth[c]
        # A dome has ~10² unknowns: the dense exact trust-region step converges
        # in a few iterations where the sparse (lsmr) one takes dozens.
        return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(row, self.L.size)).toarray()

    # -- solve and uncertainty ----------------------------------------------------------------------
    def _least_squares(self, x):
        return least_squares(self.residuals, x, jac=self.jacobian, method="trf", tr_solver="exact", x_scale="jac",
                             xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100)

    def solve(self, x0) -> tuple[np.ndarray, np.ndarray, int]:
        """Solve, re-estimate each camera's σ from its residuals, solve again: (x, J, evaluations)."""
        sol = self._least_squares(x0)
        nfev, x = sol.nfev, sol.x
        for c, rc in self.residuals_px(x).items():
            self.sigma[c] = max(float(np.sqrt(np.mean(rc**2))), 1e-3)
        sol = self._least_squares(x)
        J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
        return sol.x, J, nfev + sol.nfev

    def covariance(self, x, J) -> np.ndarray:
        """(JᵀJ)⁻¹, scaled up by the residuals' variance factor where it exceeds 1."""
        m_img = sum(2 * self.obs[k].n for k in self.keys)
        dof = max(m_img - self.L.size, 1)
        scale = float(np.sum(self.residuals(x)[:m_img] ** 2)) / dof  # ≈ 1 when the σ_c are right
        try:
            cov = np.linalg.inv(J.T @ J) * max(scale, 1.0)
        except np.linalg.LinAlgError:
            raise FitError("dome calibration: normal equations are singular (too few shared views)") from None
        if not np.all(np.isfinite(cov)):
            raise FitError("dome calibration: covariance is not finite")
        return cov

    def camera_result(self, x, cov, c: str, rc, pts) -> CameraPoseResult:
        """Camera ``c``'s solution with its uncertainty propagated to the texel grid ``pts`` (px), its
        centre (mm) and orientation (degrees); ``rc`` its residuals (px)."""
        L, intr = self.L, self.intrinsics[c]
        nth = L.nth[c]
        K, dist, Rc, tc = self.unpack_cam(x, c)
        idx = np.r_[L.camera(c)]
        Cc = cov[np.ix_(idx, idx)]
        pc = x[idx]
        Jq = _numeric_jacobian(lambda p: _project_with(p, nth, L.free[c], self.theta0[c], pts), pc)
        Sq = Jq @ Cc @ Jq.T
        sq = np.sqrt(np.maximum([np.linalg.eigvalsh(Sq[2 * i : 2 * i + 2, 2 * i : 2 * i + 2])[-1]
                                 for i in range(len(pts))], 0))
        Jc = _numeric_jacobian(lambda p: _centre_of(p[-6:]), pc)
        centre_sigma = float(np.sqrt(np.trace(Jc @ Cc @ Jc.T) / 3))
        Cr = Cc[nth : nth + 3, nth : nth + 3]
        return CameraPoseResult(
            id=c, camera=PinholeCamera(K, dist, Rc, tc, intr.image_size[0], intr.image_size[1], name=c),
            model=intr.model, covariance=Cc, sigma_px=self.sigma[c],
            rms_px=float(np.sqrt(np.mean(rc.reshape(-1, 2) ** 2) * 2)),
            n_frames=sum(1 for k in self.keys if k[0] == c), n_points=int(rc.size // 2),
            projection_sigma_rms_px=float(np.sqrt(np.mean(sq**2))), projection_sigma_max_px=float(np.max(sq)),
            centre_sigma_mm=1000 * centre_sigma, rotation_sigma_deg=float(np.degrees(np.sqrt(np.trace(Cr) / 3))),
        )


def _project_with(p, nth, free, theta0, pts):
    th = p[:nth] if nth else theta0
    K, dist = _K_dist(th, free)
    return cv2.projectPoints(pts.reshape(-1, 1, 3), p[nth : nth + 3], p[nth + 3 : nth + 6], K, dist)[0].ravel()


def _centre_of(pose):
    return -cv2.Rodrigues(pose[:3])[0].T @ pose[3:]


def _numeric_jacobian(fun, x, rel=1e-6):
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    for k in range(x.size):
        h = rel * max(1.0, abs(x[k]))
        e = np.zeros_like(x)
        e[k] = h
        J[:, k] = (fun(x + e) - fun(x - e)) / (2 * h)
    return J

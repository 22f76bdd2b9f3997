"""Intrinsics of one camera from many board views, the distortion model the
data supports, and the projection uncertainty of the result.

Solver: ``cv2.calibrateCamera`` (Zhang, "A flexible new technique for camera
calibration", IEEE TPAMI 22(11), 2000, refined by Levenberg–Marquardt over
all views) with OpenCV's pinhole + Brown–Conrady distortion model, square
pixels not assumed (fx, fy free), no skew.

Model choice: every model of :data:`DISTORTION_MODELS` is fitted and the one
with the smallest Bayesian information criterion (Schwarz, "Estimating the
dimension of a model", Ann. Statist. 6(2), 1978)

    BIC = m · ln(RSS / m) + P · ln(m),   m = 2 × corners, P = parameters

is kept: a coefficient must lower the residual by more than its ln(m) cost.

Uncertainty (as mrcal does it: "Projection uncertainty" in the mrcal
documentation, Kogan 2019–): with corner noise σ estimated from the
residuals (σ² = RSS / (m − P)), the covariance of all parameters x =
(θ, pose of each view) is Σ_x = σ² (JᵀJ)⁻¹ (Gauss–Newton at the optimum).
A pixel q is unprojected to the camera-frame point p at the working distance
d (median board distance); that point is fixed to the calibration objects as
the mean over views i of its board-frame coordinates p_i = R_iᵀ(p − t_i); and
the uncertainty is that of its projection

    q(x) = π( mean_i (R_i p_i + t_i) ; θ ),   Σ_q = J_q Σ_x J_qᵀ.

Fixing p to the boards, not to the camera frame, is what makes the number
meaningful: a shift of the principal point that a rotation of every view
compensates changes nothing that can be observed, and must not count (it
dominates for the narrow lenses of the dome).  The reported 1-σ uncertainty
at a pixel is the standard deviation in the worst direction, √λ_max(Σ_q).
What matters downstream, the sample's texels in a dome camera, comes from
:mod:`.extrinsics` in the dome frame, where no such choice is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import FitError
from .detect import MIN_CORNERS, BoardDetection

__all__ = [
    "DISTORTION_MODELS",
    "IntrinsicsResult",
    "calibrate_intrinsics",
    "fit_intrinsics_model",
    "pixel_grid",
]

#: Distortion models tried, simplest first: indices into OpenCV's
#: (k1, k2, p1, p2, k3) that are free, and the calibrateCamera flags.
DISTORTION_MODELS: dict[str, tuple[tuple[int, ...], int]] = {
    "none": ((), cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
    "k1": ((0,), cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
    "k1k2": ((0, 1), cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
    "k1k2p1p2": ((0, 1, 2, 3), cv2.CALIB_FIX_K3),
    "k1k2p1p2k3": ((0, 1, 2, 3, 4), 0),
}
_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")


@dataclass
class IntrinsicsResult:
    """A calibrated camera's intrinsics, their covariance and statistics.

    params: names of the free parameters (fx fy cx cy and the free distortion
    coefficients), covariance: their P×P covariance; sigma_px: the corner
    noise estimated from the residuals; per_view_rms: RMS residual of each
    view (pixels); rvecs/tvecs: board → camera of each view; models: every
    model tried, (name, rms, bic)."""

    K: np.ndarray
    dist: np.ndarray
    model: str
    image_size: tuple[int, int]
    params: list[str]
    covariance: np.ndarray
    rms_px: float
    sigma_px: float
    per_view_rms: np.ndarray
    n_points: int
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    models: list[tuple[str, float, float]] = field(default_factory=list)
    full_covariance: np.ndarray | None = None
    working_distance: float = float("nan")
    projection_sigma_rms_px: float = float("nan")
    projection_sigma_max_px: float = float("nan")

    @property
    def n_views(self) -> int:
        return len(self.rvecs)

    @property
    def free(self) -> tuple[int, ...]:
        return DISTORTION_MODELS[self.model][0]

    def projection_covariance(self, pixels, distance=None) -> np.ndarray:
        """Σ_q (n, 2, 2) at the pixels (n, 2) for points at ``distance``
        (default: the working distance), fixed to the calibration objects
        (module docstring)."""
        J = self.projection_jacobian(pixels, distance)
        return J @ self.full_covariance @ np.swapaxes(J, 1, 2)

    def projection_jacobian(self, pixels, distance=None) -> np.ndarray:
        """J_q (n, 2, P_all) of q(x) (module docstring) w.r.t. all parameters."""
        d = self.working_distance if distance is None else float(distance)
        v = _camera_rays(self.K, self.dist, pixels)
        p = d * v / np.linalg.norm(v, axis=1, keepdims=True)
        return _mean_frame_jacobian(self.K, self.dist, self.free, self.rvecs, self.tvecs, p)

    def projection_sigma(self, pixels, distance=None) -> np.ndarray:
        """1-σ uncertainty (n,) in the worst direction at the pixels (n, 2)."""
        return np.sqrt(np.linalg.eigvalsh(self.projection_covariance(pixels, distance))[:, -1])


def _rotation_derivatives(rvec, point_board) -> np.ndarray:
    """∂(R(r)·p)/∂r (n, 3, 3) by central differences (R: cv2.Rodrigues)."""
    out = np.empty((len(point_board), 3, 3))
    h = 1e-7
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        Rp = cv2.Rodrigues(np.asarray(rvec, np.float64) + e)[0]
        Rm = cv2.Rodrigues(np.asarray(rvec, np.float64) - e)[0]
        out[:, :, k] = point_board @ ((Rp - Rm) / (2 * h)).T
    return out


def _mean_frame_jacobian(K, dist, free, rvecs, tvecs, p_cam) -> np.ndarray:
    """∂q/∂x (n, 2, 4 + |free| + 6V) of q(x) = π(mean_i(R_i p_i + t_i); θ),
    p_i = R_iᵀ(p_cam − t_i), at the optimum (where mean_i(...) = p_cam)."""
    n, nv = len(p_cam), len(rvecs)
    nt = 4 + len(free)
    _, jac = cv2.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, _dist5(dist))
    jac = jac.reshape(n, 2, -1)
    dq_dp = jac[:, :, 3:6]  # ∂π/∂tvec at rvec = 0 is ∂π/∂p
    J = np.zeros((n, 2, nt + 6 * nv))
    J[:, :, :nt] = jac[:, :, [6, 7, 8, 9] + [10 + i for i in free]]
    for i, (r, t) in enumerate(zip(rvecs, tvecs)):
        R = cv2.Rodrigues(r)[0]
        p_i = (p_cam - t) @ R  # Rᵀ(p − t), row vectors
        dR = _rotation_derivatives(r, p_i)
        J[:, :, nt + 6 * i : nt + 6 * i + 3] = dq_dp @ dR / nv
        J[:, :, nt + 6 * i + 3 : nt + 6 * i + 6] = dq_dp / nv
    return J


def pixel_grid(width: int, height: int, nx: int = 9, ny: int = 7) -> np.ndarray:
    """nx × ny pixels (n, 2) evenly spread over the image, corners included."""
    x, y = np.meshgrid(np.linspace(0, width - 1, nx), np.linspace(0, height - 1, ny))
    return np.stack([x.ravel(), y.ravel()], axis=-1)


def _camera_rays(K, dist, pixels) -> np.ndarray:
    px = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xy = cv2.undistortPoints(px, K, dist, None, None, None, crit).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def _dist5(dist) -> np.ndarray:
    d = np.zeros(5)
    v = np.asarray(dist, np.float64).ravel()
    d[: min(5, v.size)] = v[:5]
    return d


def _normal_matrix(K, dist, free, obj, img, rvecs, tvecs):
    """JᵀJ over all parameters x = (θ, r_1, t_1, …) and the RSS."""
    nt, nv = 4 + len(free), len(rvecs)
    N = np.zeros((nt + 6 * nv, nt + 6 * nv))
    rss = 0.0
    cols = [6, 7, 8, 9] + [10 + i for i in free]
    for i, (o, q, r, t) in enumerate(zip(obj, img, rvecs, tvecs)):
        proj, jac = cv2.projectPoints(o.reshape(-1, 1, 3), r, t, K, _dist5(dist))
        rss += float(np.sum((proj.reshape(-1, 2) - q) ** 2))
        J = np.zeros((len(jac), nt + 6 * nv))
        J[:, :nt] = jac[:, cols]
        J[:, nt + 6 * i : nt + 6 * i + 6] = jac[:, :6]
        N += J.T @ J
    return N, rss


def fit_intrinsics_model(detections: list[BoardDetection], image_size, model: str, K0=None):
    """calibrateCamera with one distortion model; returns
    (K, dist, rvecs, tvecs, JᵀJ over (θ, poses), rss)."""
    free, flags = DISTORTION_MODELS[model]
    obj = [d.object_points.astype(np.float32) for d in detections]
    img = [d.image_points.astype(np.float32) for d in detections]
    K = np.eye(3) if K0 is None else np.asarray(K0, np.float64).copy()
    if K0 is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(int(v) for v in image_size), K, np.zeros(5), flags=flags, criteria=crit)
    dist = _dist5(dist)
    rvecs = [np.asarray(r, np.float64).ravel() for r in rvecs]
    tvecs = [np.asarray(t, np.float64).ravel() for t in tvecs]
    info, rss = _normal_matrix(K, dist, free, [o.astype(np.float64) for o in obj],
                               [q.astype(np.float64) for q in img], rvecs, tvecs)
    return K, dist, rvecs, tvecs, info, rss


def _fit_models(views, size, names: list[str], name: str):
    """Fit each distortion model of ``names`` that the corners over-determine: the fits and a table
    (model, RMS px, BIC) that includes the models OpenCV failed on (BIC inf)."""
    m = 2 * sum(d.n for d in views)
    fits, table = {}, []
    for n in names:
        free = DISTORTION_MODELS[n][0]
        p = 4 + len(free) + 6 * len(views)
        if m <= p:
            continue
        try:
            fit = fit_intrinsics_model(views, size, n)
        except cv2.error:
            table.append((n, float("nan"), float("inf")))
            continue
        rss = fit[5]
        bic = m * np.log(max(rss, 1e-300) / m) + p * np.log(m)
        fits[n] = fit
        table.append((n, float(np.sqrt(rss / (m / 2))), float(bic)))
    if not fits:
        raise FitError(f"{name}: calibration failed for every distortion model ({m // 2} corners in {len(views)} views)")
    return fits, table


def _per_view_rms(views, rvecs, tvecs, K, dist) -> np.ndarray:
    """Each view's reprojection RMS (px)."""
    per_view = []
    for d, r, t in zip(views, rvecs, tvecs):
        proj = cv2.projectPoints(d.object_points.reshape(-1, 1, 3), r, t, K, dist)[0].reshape(-1, 2)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - d.image_points) ** 2, axis=1)))))
    return np.array(per_view)


def _refuse_uncertain(res: IntrinsicsResult, name: str, max_focal_rel_sigma: float,
                      max_projection_sigma_px: float) -> None:
    """FitError when the focal length or the projection is too uncertain to trust."""
    rel_f = float(np.sqrt(res.covariance[0, 0]) / res.K[0, 0])
    if not np.isfinite(rel_f) or rel_f > max_focal_rel_sigma:
        raise FitError(
            f"{name}: focal length undetermined (±{100 * rel_f:.2g} %, limit {100 * max_focal_rel_sigma:g} %): "
            "the views are nearly parallel; tilt the board in different directions"
        )
    if not np.isfinite(res.projection_sigma_max_px) or res.projection_sigma_max_px > max_projection_sigma_px:
        raise FitError(
            f"{name}: calibration too uncertain: 1-σ projection uncertainty up to "
            f"{res.projection_sigma_max_px:.3g} px (limit {max_projection_sigma_px:g}), focal length ±{100 * rel_f:.2g} %; "
            "take more views, tilted in different directions"
        )


def calibrate_intrinsics(
    detections: list[BoardDetection],
    image_size=None,
    *,
    model: str = "auto",
    min_views: int = 4,
    max_projection_sigma_px: float = 2.0,
    max_focal_rel_sigma: float = 0.05,
    name: str = "camera",
) -> IntrinsicsResult:
    """Calibrate one camera from board detections (views that are not ``ok`` are skipped).

    Parameters
    ----------
    detections : list of BoardDetection
        The board seen in several poses.
    image_size : (width, height), optional
        Default: the first usable view's.
    model : str
        A key of :data:`DISTORTION_MODELS` or "auto" (smallest BIC).
    min_views : int
        The fewest usable views accepted.
    max_projection_sigma_px : float
        The largest worst-case 1-σ projection uncertainty over the image accepted.
    max_focal_rel_sigma : float
        The largest relative 1-σ of the focal length accepted (views all
        nearly parallel confound focal length with distance; Zhang 2000
        §3.3: parallel planes add no constraint).
    name : str
        The camera's name in error messages.

    Returns
    -------
    IntrinsicsResult
        The camera matrix, distortion, their covariance and the fit's statistics.

    Raises
    ------
    FitError
        With a one-line reason: too few usable views, or a result too uncertain to trust.
    """
    views = [d for d in detections if d.ok and d.n >= MIN_CORNERS]
    if len(views) < min_views:
        raise FitError(f"{name}: {len(views)} usable board views (of {len(detections)}), need at least {min_views}")
    size = tuple(image_size) if image_size is not None else views[0].image_size
    m = 2 * sum(d.n for d in views)
    names = list(DISTORTION_MODELS) if model == "auto" else [model]
    if any(n not in DISTORTION_MODELS for n in names):
        raise FitError(f"{name}: unknown distortion model {model!r} (choose from auto, {', '.join(DISTORTION_MODELS)})")
    fits, table = _fit_models(views, size, names, name)
    best = min(fits, key=lambda n: dict((t[0], t[2]) for t in table)[n])
    K, dist, rvecs, tvecs, info, rss = fits[best]
    free = DISTORTION_MODELS[best][0]
    p = 4 + len(free) + 6 * len(views)
    sigma2 = rss / (m - p)
    try:
        full = sigma2 * np.linalg.inv(info)
    except np.linalg.LinAlgError:
        raise FitError(f"{name}: intrinsics are not determined by these views (singular normal equations)") from None
    nt = 4 + len(free)
    res = IntrinsicsResult(
        K=K, dist=dist, model=best, image_size=(int(size[0]), int(size[1])),
        params=["fx", "fy", "cx", "cy"] + [_DIST_NAMES[i] for i in free],
        covariance=full[:nt, :nt], rms_px=float(np.sqrt(rss / (m / 2))), sigma_px=float(np.sqrt(sigma2 / 1.0)),
        per_view_rms=_per_view_rms(views, rvecs, tvecs, K, dist), n_points=m // 2, rvecs=rvecs, tvecs=tvecs,
        models=table, full_covariance=full, working_distance=float(np.median([np.linalg.norm(t) for t in tvecs])),
    )
    s = res.projection_sigma(pixel_grid(*res.image_size))
    res.projection_sigma_rms_px = float(np.sqrt(np.mean(s**2)))
    res.projection_sigma_max_px = float(np.max(s))
    _refuse_uncertain(res, name, max_focal_rel_sigma, max_projection_sigma_px)
    return res

"""Joint nonlinear refinement of T_flange_cam and T_base_target over every corner's
reprojection error, with a robust loss, outlier-view rejection and a covariance estimate.

Model, per view i and corner k (pinhole after undistorting the observations):
    T_base_flange_i = measured_i (+) delta_i     (rotation right-multiplied, translation added)
    p_cam = inv(T_flange_cam) @ inv(T_base_flange_i) @ T_base_target @ p_target[k]
    r_ik  = (project(K, p_cam) - u_ik) / sigma_px_i               (2 residuals per corner)
    prior_i = (w_i / sigma_rot, dt_i / sigma_trans)              (6 residuals per view)
The flange poses are measurements too: each view gets a small correction delta_i held by its
prior. Without it (sigma_rot = 0), a 0.01 deg robot noise was measured to pull the rotation of
T_flange_cam 0.1 deg along the weak direction of reprojection-only models (turning the camera
about the board centre, which every view looks at from about the same distance), which is
worse than the closed-form methods. Parameters: 12 local increments, X = (R_X0 exp(w_X),
t_X0 + dt_X), same for Y, then 6 per view.

The weights are estimated from the data (variance components, `estimate_noise_sigmas`): the
configured sigmas only start the estimate. With fixed sigmas the balance between corners and
flange priors is whatever the configuration guessed; in the simulated cell the corners are
good to 0.04 px and the flange poses to 1e-5 rad, and the guessed 0.3 px / 0.02 deg prior let
each view's flange correction absorb its own board-pose error. The corner noise is estimated
per view (sigma_px_i): rendered and real views differ 2-3x in corner quality (shadow edges,
distance, blur), and a pooled sigma lets the worst views pull as hard as the best. In the
simulated cell (`calibrate --sim`, seeds 0-7) it took the median translation error from 0.0081
to 0.0062 mm; the rotation error stayed at 0.0015 deg.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import sparse
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calib.target import BoardView
from motion.transforms import inv_T, make_T
from perception.frames import Intrinsics


@dataclass(frozen=True)
class RefineOptions:
    """loss: scipy robust loss ("soft_l1", "huber", "cauchy", "linear") on the whitened residuals,
    robust beyond f_scale sigmas; corner_sigma_px: corner noise (px, per axis); robot_rot_sigma_deg /
    robot_trans_sigma_m: noise of the reported flange pose (0 takes the flange poses as exact).
    A view is an outlier when its RMS (px) exceeds max(outlier_factor x median view RMS,
    min_outlier_px) or its flange correction exceeds max_flange_sigmas; at most max_rounds rounds.
    noise_rounds: re-estimations of the three sigmas from the residuals (variance components)
    per round, 0 keeps them as given; min_*: floors of those estimates (they keep the problem
    conditioned when a source is noise-free, as the simulator's flange poses nearly are)."""

    loss: str = "soft_l1"
    f_scale: float = 3.0
    corner_sigma_px: float = 0.3
    robot_rot_sigma_deg: float = 0.02
    robot_trans_sigma_m: float = 1e-4
    outlier_factor: float = 3.0
    min_outlier_px: float = 1.0
    max_flange_sigmas: float = 6.0
    max_rounds: int = 3
    min_views: int = 3
    noise_rounds: int = 4
    per_view_corner_noise: bool = True
    min_corner_sigma_px: float = 0.005
    min_robot_rot_sigma_deg: float = 1e-4
    min_robot_trans_sigma_m: float = 5e-7


@dataclass
class RefineResult:
    """T_flange_cam, T_base_target (4x4); used: input indices kept; rejected: index -> reason;
    per_view_rms_px: index -> RMS (px) under the final model (rejected views too);
    view_corner_sigma_px: index -> the corner noise (px, per axis) estimated for that used view;
    covariance: 12x12 over [w_X (rad), dt_X (m), w_Y (rad), dt_Y (m)] (w_X in cam axes);
    rms_px over the inlier corners."""

    T_flange_cam: np.ndarray
    T_base_target: np.ndarray
    used: list[int]
    rejected: dict[int, str]
    per_view_rms_px: dict[int, float]
    covariance: np.ndarray
    rms_px: float
    n_residuals: int
    residuals_px: dict[int, np.ndarray] = field(default_factory=dict)
    noise: dict[str, float] = field(default_factory=dict)
    view_corner_sigma_px: dict[int, float] = field(default_factory=dict)

    @property
    def rotation_std_deg(self) -> float:
        """1-sigma rotation uncertainty of T_flange_cam along its worst axis (deg)."""
        return float(np.rad2deg(np.sqrt(max(np.linalg.eigvalsh(self.covariance[:3, :3]).max(), 0.0))))

    @property
    def translation_std_mm(self) -> float:
        """1-sigma translation uncertainty of T_flange_cam along its worst axis (mm)."""
        return float(1000.0 * np.sqrt(max(np.linalg.eigvalsh(self.covariance[3:6, 3:6]).max(), 0.0)))


def _apply(T0: np.ndarray, delta: np.ndarray) -> np.ndarray:
    return make_T(T0[:3, :3] @ Rotation.from_rotvec(delta[:3]).as_matrix(), T0[:3, 3] + delta[3:6])


def undistorted_corners(view: BoardView, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 2) corners of a view mapped to the ideal pinhole image of the same K (px)."""
    if not np.any(intrinsics.dist):
        return np.asarray(view.corners_px, np.float64)
    pts = cv2.undistortPoints(np.asarray(view.corners_px, np.float64).reshape(-1, 1, 2), intrinsics.K,
                              np.asarray(intrinsics.dist, np.float64), P=intrinsics.K)
    return pts.reshape(-1, 2)


class _Problem:
    """The residuals of a fixed set of views; p = [w_X, dt_X, w_Y, dt_Y, (w_i, dt_i) per view]."""

    def __init__(self, T_base_flange: np.ndarray, views: list[BoardView], intrinsics: Intrinsics,
                 indices: list[int], options: RefineOptions, view_sigma_px: np.ndarray | None = None) -> None:
        self.indices = list(indices)
        self.T_bf = np.asarray(T_base_flange, np.float64)[self.indices]
        counts = [views[i].n_corners for i in indices]
        self.view_of = np.repeat(np.arange(len(indices)), counts)
        self.P = np.concatenate([views[i].points_target for i in indices])
        self.uv = np.concatenate([undistorted_corners(views[i], intrinsics) for i in indices])
        self.K = intrinsics.K
        self.view_sigma_px = (np.full(len(indices), options.corner_sigma_px) if view_sigma_px is None
                              else np.asarray(view_sigma_px, np.float64))
        self.sigma_px = self.view_sigma_px[self.view_of][:, None]      # (M, 1) per corner
        self.per_view = options.robot_rot_sigma_deg > 0 and options.robot_trans_sigma_m > 0
        self.sig_rot = np.deg2rad(options.robot_rot_sigma_deg)
        self.sig_t = options.robot_trans_sigma_m
        self.n_params = 12 + (6 * len(indices) if self.per_view else 0)

    def flange_poses(self, p: np.ndarray) -> np.ndarray:
        if not self.per_view:
            return self.T_bf
        d = p[12:].reshape(-1, 6)
        out = self.T_bf.copy()
        out[:, :3, :3] = self.T_bf[:, :3, :3] @ Rotation.from_rotvec(d[:, :3]).as_matrix()
        out[:, :3, 3] += d[:, 3:]
        return out

    def pixel_residuals(self, X: np.ndarray, Y: np.ndarray, T_bf: np.ndarray) -> np.ndarray:
        """(M, 2) reprojection residuals (px) with flange poses T_bf (n, 4, 4)."""
        R_fb = np.transpose(T_bf[:, :3, :3], (0, 2, 1))
        t_fb = -np.einsum("nij,nj->ni", R_fb, T_bf[:, :3, 3])
        p_base = self.P @ Y[:3, :3].T + Y[:3, 3]
        p_flange = np.einsum("mij,mj->mi", R_fb[self.view_of], p_base) + t_fb[self.view_of]
        p_cam = (p_flange - X[:3, 3]) @ X[:3, :3]
        z = np.where(np.abs(p_cam[:, 2]) < 1e-9, 1e-9, p_cam[:, 2])
        u = self.K[0, 0] * p_cam[:, 0] / z + self.K[0, 2]
        v = self.K[1, 1] * p_cam[:, 1] / z + self.K[1, 2]
        return np.stack([u, v], axis=1) - self.uv

    def whitened(self, p: np.ndarray, X0: np.ndarray, Y0: np.ndarray) -> np.ndarray:
        r = (self.pixel_residuals(_apply(X0, p[:6]), _apply(Y0, p[6:12]), self.flange_poses(p)) / self.sigma_px).ravel()
        if not self.per_view:
            return r
        d = p[12:].reshape(-1, 6)
        return np.concatenate([r, (d[:, :3] / self.sig_rot).ravel(), (d[:, 3:] / self.sig_t).ravel()])

    def per_view_rms(self, r: np.ndarray) -> np.ndarray:
        sq = np.bincount(self.view_of, weights=np.sum(r**2, axis=1), minlength=len(self.indices))
        n = np.bincount(self.view_of, minlength=len(self.indices))
        return np.sqrt(sq / np.maximum(n, 1))


    def jacobian(self, p: np.ndarray, X0: np.ndarray, Y0: np.ndarray, step: float = 1e-7) -> sparse.csr_matrix:
        """Sparse Jacobian of `whitened` by forward differences. View i's corrections touch only
        view i's corners and its prior, so the per-view columns are differenced together and a
        Jacobian costs 12 + 6 evaluations whatever the number of views."""
        f0 = self.whitened(p, X0, Y0)
        n_px = 2 * len(self.view_of)
        rows, cols, vals = [], [], []
        all_rows = np.arange(f0.size)
        for j in range(12):
            dp = p.copy()
            dp[j] += step
            rows.append(all_rows)
            cols.append(np.full(f0.size, j))
            vals.append((self.whitened(dp, X0, Y0) - f0) / step)
        if self.per_view:
            n = len(self.indices)
            view_of_row = np.repeat(self.view_of, 2)
            for c in range(6):
                dp = p.copy()
                dp[12 + c::6] += step
                rows.append(np.arange(n_px))
                cols.append(12 + 6 * view_of_row + c)
                vals.append((self.whitened(dp, X0, Y0)[:n_px] - f0[:n_px]) / step)
            k = np.arange(n)
            for c in range(3):
                rows += [n_px + 3 * k + c, n_px + 3 * n + 3 * k + c]
                cols += [12 + 6 * k + c, 12 + 6 * k + 3 + c]
                vals += [np.full(n, 1.0 / self.sig_rot), np.full(n, 1.0 / self.sig_t)]
        return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(f0.size, p.size))


def _solve(problem: _Problem, X0: np.ndarray, Y0: np.ndarray, options: RefineOptions):
    res = least_squares(problem.whitened, np.zeros(problem.n_params), jac=problem.jacobian, args=(X0, Y0),
                        loss=options.loss, f_scale=options.f_scale, x_scale="jac", method="trf",
                        tr_solver="lsmr", xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
    return _apply(X0, res.x[:6]), _apply(Y0, res.x[6:12]), res


def estimate_noise_sigmas(problem: _Problem, p: np.ndarray, X0: np.ndarray, Y0: np.ndarray,
                          options: RefineOptions) -> tuple[RefineOptions, np.ndarray]:
    """Variance-component (Helmert / Foerstner) update of the corner, flange-rotation and
    flange-translation sigmas at the solution p: each group's new variance is its weighted
    residual sum of squares over its redundancy n_g - tr(J_g N^-1 J_g^T). Returns options with
    the three pooled sigmas replaced (clipped to their floors; flange sigmas only when per-view
    corrections are on) and the (n_views,) corner sigmas (px): one per view when
    options.per_view_corner_noise, else the pooled one repeated."""
    J = problem.jacobian(p, X0, Y0).toarray()
    f = problem.whitened(p, X0, Y0)
    Ninv = np.linalg.pinv(J.T @ J)
    leverage = np.einsum("ij,jk,ik->i", J, Ninv, J)        # diagonal of the hat matrix
    n_px = 2 * len(problem.view_of)

    def scale(rows, weights=1.0) -> float:
        redundancy = max(float(np.size(f[rows]) - leverage[rows].sum()), 1.0)
        return float(np.sqrt(np.sum((weights * f[rows]) ** 2) / redundancy))

    px_rows = np.arange(n_px)
    row_view = np.repeat(problem.view_of, 2)                 # whitened rows are (u, v) per corner
    pooled = scale(px_rows, problem.view_sigma_px[row_view])  # RMS of the raw pixel residuals
    new = {"corner_sigma_px": max(pooled, options.min_corner_sigma_px)}
    if options.per_view_corner_noise:
        view_sigma = np.array([problem.view_sigma_px[k] * scale(px_rows[row_view == k])
                               for k in range(len(problem.indices))])
    else:
        view_sigma = np.full(len(problem.indices), new["corner_sigma_px"])
    if problem.per_view:
        n = len(problem.indices)
        new["robot_rot_sigma_deg"] = max(options.robot_rot_sigma_deg * scale(slice(n_px, n_px + 3 * n)),
                                         options.min_robot_rot_sigma_deg)
        new["robot_trans_sigma_m"] = max(options.robot_trans_sigma_m * scale(slice(n_px + 3 * n, n_px + 6 * n)),
                                         options.min_robot_trans_sigma_m)
    return replace(options, **new), np.maximum(view_sigma, options.min_corner_sigma_px)


def _global_covariance(H: np.ndarray, n_views: int) -> np.ndarray:
    """12x12 covariance of the global parameters from the normal matrix H: the inverse of the
    Schur complement over the block-diagonal per-view part (6x6 blocks)."""
    A = H[:12, :12]
    if n_views == 0:
        return np.linalg.pinv(A)
    B = H[:12, 12:].reshape(12, n_views, 6).transpose(1, 0, 2)          # (n, 12, 6)
    D = np.array([H[12 + 6 * k:18 + 6 * k, 12 + 6 * k:18 + 6 * k] for k in range(n_views)])
    S = A - np.einsum("nij,njk,nlk->il", B, np.linalg.inv(D), B)
    return np.linalg.pinv(S)


def refine_hand_eye(T_base_flange: np.ndarray, views: list[BoardView], intrinsics: Intrinsics,
                    T_flange_cam0: np.ndarray, T_base_target0: np.ndarray, indices: list[int] | None = None,
                    options: RefineOptions = RefineOptions()) -> RefineResult:
    """Refine (T_flange_cam, T_base_target) from an initial guess over the views `indices`
    (default: all). T_base_flange (N, 4, 4) in metres; views[i] must carry corners and points."""
    used = list(range(len(views))) if indices is None else list(indices)
    rejected: dict[int, str] = {}
    X, Y = T_flange_cam0, T_base_target0
    view_sigma: dict[int, float] = {}      # input index -> estimated corner sigma (px)

    def problem_for(used_now: list[int]) -> _Problem:
        sig = [view_sigma.get(i, options.corner_sigma_px) for i in used_now]
        return _Problem(T_base_flange, views, intrinsics, used_now, options, np.array(sig))

    rounds = 0
    while True:
        problem = problem_for(used)
        X, Y, res = _solve(problem, X, Y, options)
        for _ in range(options.noise_rounds):
            at = np.concatenate([np.zeros(12), res.x[12:]])      # the solution, linearised at (X, Y)
            options, sig = estimate_noise_sigmas(problem, at, X, Y, options)
            view_sigma.update(zip(used, sig.tolist()))
            problem = problem_for(used)
            X, Y, res = _solve(problem, X, Y, options)
        T_bf = problem.flange_poses(res.x)
        r_px = problem.pixel_residuals(X, Y, T_bf)
        if rounds >= options.max_rounds:
            break
        rms = problem.per_view_rms(r_px)
        limit = max(options.outlier_factor * float(np.median(rms)), options.min_outlier_px)
        bad = {int(k): (f"outlier: reprojection {rms[k]:.2f} px RMS under the joint model (limit {limit:.2f} px "
                        f"= max({options.outlier_factor:g} x median, {options.min_outlier_px:g} px))")
               for k in np.nonzero(rms > limit)[0]}
        if problem.per_view:
            d = res.x[12:].reshape(-1, 6)
            sig = np.maximum(np.linalg.norm(d[:, :3], axis=1) / problem.sig_rot, np.linalg.norm(d[:, 3:], axis=1) / problem.sig_t)
            for k in np.nonzero(sig > options.max_flange_sigmas)[0]:
                bad.setdefault(int(k), (f"outlier: its flange pose disagrees with the image by "
                                        f"{1000 * np.linalg.norm(d[k, 3:]):.2f} mm / {np.rad2deg(np.linalg.norm(d[k, :3])):.3f} deg "
                                        f"({sig[k]:.1f} sigma, limit {options.max_flange_sigmas:g}); was the pose read while moving?"))
        severity = sorted(bad, key=lambda k: -rms[k])
        drop = set(severity[:max(len(used) - options.min_views, 0)])
        if not drop:
            break
        for k in drop:
            rejected[used[k]] = bad[k]
        used = [i for k, i in enumerate(used) if k not in drop]
        rounds += 1
    J = sparse.csr_matrix(res.jac)
    dof = max(res.fun.size - J.shape[1], 1)
    scale2 = max(float(np.sum(res.fun**2) / dof), 1.0)   # never claim better than the assumed noise
    covariance = scale2 * _global_covariance((J.T @ J).toarray(), len(used) if problem.per_view else 0)
    per_view = dict(zip(used, problem.per_view_rms(r_px).tolist()))
    residuals = {i: r_px[problem.view_of == k] for k, i in enumerate(used)}
    for i in rejected:   # rejected views, evaluated under the final model (their flange pose as measured)
        single = _Problem(T_base_flange, views, intrinsics, [i], options)
        rp = single.pixel_residuals(X, Y, single.T_bf)
        per_view[i] = float(np.sqrt(np.mean(np.sum(rp**2, axis=1))))
        residuals[i] = rp
    noise = {"corner_sigma_px": options.corner_sigma_px, "robot_rot_sigma_deg": options.robot_rot_sigma_deg,
             "robot_trans_sigma_m": options.robot_trans_sigma_m}
    return RefineResult(X, Y, used, rejected, per_view, covariance,
                        float(np.sqrt(np.mean(np.sum(r_px**2, axis=1)))), int(r_px.size), residuals, noise,
                        dict(zip(used, problem.view_sigma_px.tolist())))

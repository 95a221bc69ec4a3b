"""Visual-inertial initialisation from motion, VINS-Mono style, over a short window of keyframes.

The steps follow VINS-Mono's initialiser (Qin, Li, Shen, T-RO 2018, section V), with the visual
structure computed with the gyro's rotations instead of a five-point SfM, which makes it linear:

1. **Up-to-scale structure.** Body rotations ``dR_k = R_b0_bk`` from integrating the gyro
   (bias b_g) from the window's first keyframe; camera rotations ``dR_k R_bc``. With rotations
   known, every track observation (normalised u, v at keyframe k of landmark l) is linear in the
   camera centres ``c_k`` and the landmark ``x_l``: ``(col_0 - u col_2) . (x_l - c_k) = 0`` and
   ``(col_1 - v col_2) . (x_l - c_k) = 0`` (``col_i`` the camera rotation's columns). With
   ``c_0 = 0``, landmarks eliminated per landmark (Schur complement), the centres are the
   smallest eigenvector of the reduced 3(K-1) x 3(K-1) matrix (the linear "known-rotation
   translation" problem), signed so the points lie in front; rows are reweighted by
   ``f / depth`` three times, so residuals are reprojection errors in pixels.
2. **Gyro bias.** b_g minimises that pixel residual (``scipy.optimize.least_squares``, 3
   parameters, a weak prior ``gyro_bias_sigma``): wrong rotations do not fit the tracks.
3. **Scale, gravity, velocity** (VINS-Mono's ``LinearAlignment``): with ``dP_k`` the
   gravity-free double integral of the accelerometer (bias 0) and ``t_bc`` the lever arm, each
   keyframe gives ``s c_k - v0 tau_k - g tau_k^2 / 2 = dP_k + (dR_k - I) t_bc`` (3 equations,
   b0 frame), a linear least squares in s, v0, g.
4. **Gravity refinement** (VINS-Mono's ``RefineGravity``): g = G n + B w on the tangent plane of
   the current direction n, solved for (s, v0, w) and renormalised, four times.
5. **Observability.** The relative standard deviation of s from that last solve (covariance
   ``sigma^2 (A^T A)^-1``, sigma from its residual). At constant velocity s and v0 trade off
   exactly and std(s) / s grows without bound; at rest there is no parallax (step 1 refuses).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation


class NotObservable(Exception):
    """The window does not determine the state (too little parallax or acceleration)."""

    def __init__(self, reason: str, scale_rel_std: float = float("inf")) -> None:
        super().__init__(reason)
        self.reason = reason
        self.scale_rel_std = scale_rel_std


@dataclass(frozen=True)
class MotionInitConfig:
    """Settings of :func:`initialise_from_motion`."""

    min_track_keyframes: int = 3
    min_parallax_deg: float = 1.0
    min_landmarks: int = 15
    max_landmarks: int = 120
    max_scale_rel_std: float = 0.05
    max_rms_px: float = 3.0
    gyro_bias_sigma: float = 0.05


@dataclass(frozen=True)
class MotionInit:
    """The state at the window's first keyframe, and how well the window determined it.

    ``R_b0_world`` is not fixed by the data beyond gravity: yaw is set to 0 (the gauge).
    """

    R_world_b0: np.ndarray       # (3,3)
    v_world_m_s: np.ndarray      # (3,)
    bias_gyro_rad_s: np.ndarray  # (3,)
    gravity_b0_m_s2: np.ndarray  # (3,) gravity in b0, before the yaw-free rotation to the world
    velocity_sigma_m_s: float
    tilt_sigma_rad: float
    scale_rel_std: float
    path_m: float
    rms_px: float
    landmarks: int
    keyframes: int
    solve_s: float


def gravity_attitude(f_body: np.ndarray) -> np.ndarray:
    """R_world_body with zero yaw that maps the specific force at rest ``f_body`` (= -g in the
    body frame) onto +z (the world is z-up)."""
    z = f_body / np.linalg.norm(f_body)
    axis = np.cross(z, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(z[2])
    rv = axis / s * np.arctan2(s, c) if s > 1e-12 else np.zeros(3)
    R = Rotation.from_rotvec(rv)
    yaw = R.as_euler("ZYX")[0]
    return (Rotation.from_euler("Z", -yaw) * R).as_matrix()


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """(N,3) rotation vectors -> (N,3,3) rotation matrices."""
    return Rotation.from_rotvec(w).as_matrix()


def imu_deltas(imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, kf_t_ns: np.ndarray,
               bias_gyro: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gyro / accelerometer integration from keyframe 0 to each keyframe, in b0, gravity-free.

    Sample i is held over [t_i, t_i+1] and cut at the keyframe stamps (as the VIO's
    preintegration does). Returns dR (K,3,3) = R_b0_bk, dP (K,3) = double integral of
    R_b0_b(t) a(t) (accelerometer bias 0), and J (K,3,3), the first-order effect of a gyro-bias
    change db on the rotations: dR_k(b + db) ~ dR_k(b) Exp(-J_k db) (Forster et al. 2017, eq. 44,
    with the right Jacobian of each small step taken as identity).
    """
    t = np.asarray(imu_t_ns, np.int64)
    kf = np.asarray(kf_t_ns, np.int64)
    i0 = max(int(np.searchsorted(t, kf[0], side="right")) - 1, 0)
    i1 = int(np.searchsorted(t, kf[-1], side="left"))
    cuts = np.unique(np.concatenate([t[i0 + 1:i1], kf]))
    cuts = cuts[(cuts >= kf[0]) & (cuts <= kf[-1])]
    idx = np.searchsorted(t, cuts[:-1], side="right") - 1
    dt = np.diff(cuts) * 1e-9
    steps = _exp_so3((gyro[idx] - bias_gyro) * dt[:, None])
    at_kf = np.searchsorted(cuts, kf)  # the cut index of each keyframe
    R = np.eye(3)
    P = np.zeros(3)
    V = np.zeros(3)
    J = np.zeros((3, 3))
    out_R, out_P, out_J = [R], [P], [J]
    for j in range(len(dt)):
        a = R @ accel[idx[j]]
        P = P + V * dt[j] + 0.5 * a * dt[j] ** 2
        V = V + a * dt[j]
        R = R @ steps[j]
        J = steps[j].T @ J + np.eye(3) * dt[j]
        if j + 1 in at_kf:
            out_R.append(R)
            out_P.append(P)
            out_J.append(J)
    return np.asarray(out_R), np.asarray(out_P), np.asarray(out_J)


@dataclass
class _Obs:
    """Observations of the window: keyframe k, landmark l, normalised (u, v), per observation (M,)."""

    k: np.ndarray
    lm: np.ndarray
    uv: np.ndarray
    n_lm: int


def _rows(obs: _Obs, dR: np.ndarray, R_bc: np.ndarray) -> np.ndarray:
    """(2M,3) the constraint rows (col_0 - u col_2, col_1 - v col_2) of each observation, in b0."""
    Rc = dR[obs.k] @ R_bc
    r1 = Rc[:, :, 0] - obs.uv[:, :1] * Rc[:, :, 2]
    r2 = Rc[:, :, 1] - obs.uv[:, 1:] * Rc[:, :, 2]
    return np.stack([r1, r2], 1).reshape(-1, 3)


class _Sfm:
    """Up-to-scale camera centres of a window with known rotations (module docstring, step 1)."""

    def __init__(self, obs: _Obs, n_kf: int, imu, kf_t: np.ndarray, R_bc: np.ndarray, f_px: float) -> None:
        self.obs, self.n_kf, self.imu, self.kf_t, self.R_bc, self.f = obs, n_kf, imu, kf_t, R_bc, f_px
        self.row_k = np.repeat(obs.k, 2)
        self.row_lm = np.repeat(obs.lm, 2)
        self.starts = np.searchsorted(self.row_lm, np.arange(obs.n_lm))  # rows are grouped by landmark
        self.weight = np.full(len(self.row_k), f_px)
        self.integrate(np.zeros(3))

    def integrate(self, bias_gyro: np.ndarray) -> None:
        """Integrate the IMU at ``bias_gyro``; :meth:`solve` corrects to first order around it."""
        self.bias0 = np.asarray(bias_gyro, np.float64)
        self.dR0, self.dP, self.J = imu_deltas(*self.imu, self.kf_t, self.bias0)

    def solve(self, bias_gyro: np.ndarray):
        """(centres (K,3) with c_0 = 0 and |c| = 1, landmarks (L,3), weighted residuals (2M,) px,
        depths (M,), dR (K,3,3), dP (K,3))."""
        dR = self.dR0 @ _exp_so3(-self.J @ (np.asarray(bias_gyro) - self.bias0))
        dP = self.dP
        rows = _rows(self.obs, dR, self.R_bc) * self.weight[:, None]
        nc = 3 * (self.n_kf - 1)
        C = np.zeros((len(rows), nc))
        moving = self.row_k > 0
        cols = 3 * (self.row_k[moving] - 1)
        for i in range(3):
            C[np.flatnonzero(moving), cols + i] = -rows[moving, i]
        Hll = np.add.reduceat(rows[:, :, None] * rows[:, None, :], self.starts, axis=0)
        Hlc = np.add.reduceat(rows[:, :, None] * C[:, None, :], self.starts, axis=0)
        HinvHlc = np.linalg.inv(Hll) @ Hlc
        S = C.T @ C - np.einsum("lij,lik->jk", Hlc, HinvHlc)
        if not np.all(np.isfinite(S)):
            raise NotObservable("the window's structure is degenerate (landmarks without depth)")
        # scipy's eigh of one eigenpair: numpy's full eigh is ~100x slower with two BLAS threads under load
        c = scipy.linalg.eigh(S, subset_by_index=[0, 0])[1][:, 0]
        x = -HinvHlc @ c
        centres = np.concatenate([np.zeros(3), c]).reshape(-1, 3)
        Rc = dR[self.obs.k] @ self.R_bc
        depth = np.einsum("ni,ni->n", Rc[:, :, 2], x[self.obs.lm] - centres[self.obs.k])
        if np.mean(depth > 0) < 0.5:  # the eigenvector's sign: points in front of the cameras
            c, x, centres, depth = -c, -x, -centres, -depth
        resid = np.einsum("ni,ni->n", rows, x[self.row_lm]) + C @ c
        return centres, x, resid, depth, dR, dP

    def reweight(self, depth: np.ndarray) -> None:
        """Rows weighted f / depth (depths relative to their median: the scale is arbitrary)."""
        med = float(np.median(np.abs(depth)))
        if not (np.isfinite(med) and med > 0):
            raise NotObservable("the window's structure is degenerate (no depth)")
        d = np.abs(depth) / med
        self.weight = np.repeat(self.f / np.maximum(d, 0.05), 2)


def _align(centres: np.ndarray, tau: np.ndarray, dR: np.ndarray, dP: np.ndarray, t_bc: np.ndarray,
           g_fixed: np.ndarray | None = None):
    """Least squares of ``s c_k - v0 tau_k - g tau_k^2 / 2 = dP_k + (dR_k - I) t_bc`` over k >= 1:
    unknowns (s, v0, g), or (s, v0, w) with g = g_fixed + T w (T the tangent basis of g_fixed).
    Returns (solution, design matrix, residual)."""
    k = slice(1, None)
    rhs = (dP[k] + np.einsum("kij,j->ki", dR[k], t_bc) - t_bc).reshape(-1)
    n = len(tau) - 1
    I = np.tile(np.eye(3), (n, 1))
    cols = [centres[k].reshape(-1, 1), -tau[k].repeat(3)[:, None] * I]
    G = -0.5 * (tau[k] ** 2).repeat(3)[:, None] * I
    if g_fixed is None:
        cols.append(G)
    else:
        cols.append(G @ _tangent_basis(g_fixed))
        rhs = rhs - G @ g_fixed
    A = np.concatenate(cols, 1)
    sol = np.linalg.lstsq(A, rhs, rcond=None)[0]
    return sol, A, rhs - A @ sol


def _tangent_basis(g: np.ndarray) -> np.ndarray:
    """(3,2) orthonormal basis of the plane perpendicular to g."""
    n = g / np.linalg.norm(g)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(n, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(n, b1)], 1)


def select_landmarks(kf_ids: list[np.ndarray], kf_uv: list[np.ndarray], cfg: MotionInitConfig) -> _Obs:
    """Tracks seen at ``min_track_keyframes`` or more keyframes; the ``max_landmarks`` longest."""
    seen: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k, (ids, uv) in enumerate(zip(kf_ids, kf_uv)):
        for tid, p in zip(np.asarray(ids, np.int64).tolist(), np.asarray(uv, np.float64)):
            seen.setdefault(tid, []).append((k, p))
    tracks = sorted((v for v in seen.values() if len(v) >= cfg.min_track_keyframes), key=len, reverse=True)
    tracks = tracks[:cfg.max_landmarks]
    k = np.array([o[0] for t in tracks for o in t], np.int64)
    lm = np.array([i for i, t in enumerate(tracks) for _ in t], np.int64)
    uv = np.array([o[1] for t in tracks for o in t], np.float64).reshape(-1, 2)
    return _Obs(k, lm, uv, len(tracks))


def _parallax_deg(obs: _Obs, dR: np.ndarray, R_bc: np.ndarray) -> np.ndarray:
    """(L,) the largest angle between a landmark's rotation-compensated bearings (first vs others)."""
    b = np.concatenate([obs.uv, np.ones((len(obs.k), 1))], 1)
    b = np.einsum("nij,nj->ni", dR[obs.k] @ R_bc, b / np.linalg.norm(b, axis=1, keepdims=True))
    first = np.searchsorted(obs.lm, np.arange(obs.n_lm))  # observations are grouped by landmark
    cos = np.clip(np.einsum("ni,ni->n", b, b[first[obs.lm]]), -1.0, 1.0)
    out = np.zeros(obs.n_lm)
    np.maximum.at(out, obs.lm, np.degrees(np.arccos(cos)))
    return out


def _keep(obs: _Obs, mask: np.ndarray) -> _Obs:
    new = -np.ones(obs.n_lm, np.int64)
    new[mask] = np.arange(int(mask.sum()))
    sel = mask[obs.lm]
    return _Obs(obs.k[sel], new[obs.lm[sel]], obs.uv[sel], int(mask.sum()))


def initialise_from_motion(kf_t_ns: np.ndarray, kf_ids: list[np.ndarray], kf_uv: list[np.ndarray],
                           imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                           T_body_cam: np.ndarray, f_px: float, gravity_m_s2: float,
                           cfg: MotionInitConfig = MotionInitConfig()) -> MotionInit:
    """The state at keyframe 0 of a window from its tracks and IMU (module docstring).

    Args:
        kf_t_ns: (K,) keyframe stamps on the IMU clock.
        kf_ids, kf_uv: per keyframe the live track ids (N_k,) and undistorted normalised points (N_k,2).
        imu_t_ns, gyro, accel: IMU samples (N,), (N,3) rad/s, (N,3) m/s^2 covering the window.
        T_body_cam: (4,4) camera -> body.
        f_px: focal length (pixel weights of the residuals).
        gravity_m_s2: |g|.

    Raises:
        NotObservable: too few landmarks with parallax, tracks that do not fit one motion, or a
            scale the window does not determine (std(s) / s above ``max_scale_rel_std``).
    """
    t_start = time.perf_counter()
    kf_t = np.asarray(kf_t_ns, np.int64)
    tau = (kf_t - kf_t[0]) * 1e-9
    imu = (np.asarray(imu_t_ns, np.int64), np.asarray(gyro, np.float64), np.asarray(accel, np.float64))
    R_bc, t_bc = T_body_cam[:3, :3], T_body_cam[:3, 3]
    obs = select_landmarks(kf_ids, kf_uv, cfg)
    if obs.n_lm:
        dR0 = imu_deltas(*imu, kf_t, np.zeros(3))[0]
        obs = _keep(obs, _parallax_deg(obs, dR0, R_bc) >= cfg.min_parallax_deg)
    if obs.n_lm < cfg.min_landmarks:
        raise NotObservable(f"{obs.n_lm} tracks over {len(kf_t)} keyframes with >= {cfg.min_parallax_deg:g} deg "
                            f"parallax (expected >= {cfg.min_landmarks})")
    sfm = _Sfm(obs, len(kf_t), imu, kf_t, R_bc, f_px)
    try:
        for _ in range(3):
            sfm.reweight(sfm.solve(np.zeros(3))[3])
        prior_w = 1.0 / cfg.gyro_bias_sigma
        bg = least_squares(lambda b: np.concatenate([sfm.solve(b)[2], prior_w * b]), np.zeros(3),
                           x_scale=0.01, max_nfev=30).x
        sfm.integrate(bg)  # exact rotations at the bias found
        sfm.reweight(sfm.solve(bg)[3])
        centres, _, resid, depth, dR, dP = sfm.solve(bg)
    except np.linalg.LinAlgError:
        raise NotObservable("the window's structure is singular") from None
    dof = max(len(resid) - 3 * obs.n_lm - 3 * (len(kf_t) - 1) + 1, 1)
    rms = float(np.sqrt(np.sum(resid ** 2) / dof))
    front = float(np.mean(depth > 0))
    if rms > cfg.max_rms_px or front < 0.9:
        raise NotObservable(f"the tracks do not fit one motion (residual {rms:.1f} px, "
                            f"{front * 100:.0f} % of points in front of the camera)")
    sol, _, _ = _align(centres, tau, dR, dP, t_bc)
    g = sol[4:]
    if not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-6:
        raise NotObservable("the alignment gave no gravity direction")
    for _ in range(4):
        g = gravity_m_s2 * g / np.linalg.norm(g)
        sol, A, res = _align(centres, tau, dR, dP, t_bc, g)
        g = g + _tangent_basis(g) @ sol[4:]
    g = gravity_m_s2 * g / np.linalg.norm(g)
    sol, A, res = _align(centres, tau, dR, dP, t_bc, g)
    scale, v0 = float(sol[0]), sol[1:4]
    sigma2 = float(res @ res) / max(len(res) - A.shape[1], 1)
    cov = sigma2 * np.linalg.pinv(A.T @ A)
    rel = float(np.sqrt(cov[0, 0]) / abs(scale)) if scale != 0 else float("inf")
    if not (scale > 0 and rel <= cfg.max_scale_rel_std):
        raise NotObservable(f"the scale is not observed (s = {scale:.3g} +- {rel * 100:.0f} %, expected "
                            f"<= {cfg.max_scale_rel_std * 100:g} %)", rel)
    path = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum() * scale)
    R_wb0 = gravity_attitude(-g)
    v_sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(cov[1:4, 1:4]))))
    tilt = float(np.sqrt(np.max(np.linalg.eigvalsh(cov[4:, 4:]))) / gravity_m_s2)
    return MotionInit(R_wb0, R_wb0 @ v0, bg, g, v_sigma, tilt, rel, path, rms, obs.n_lm, len(kf_t),
                      time.perf_counter() - t_start)

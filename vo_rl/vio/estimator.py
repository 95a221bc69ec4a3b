"""A monocular-inertial VIO on GTSAM fed by our KLT frontend's tracks.

Per keyframe j (images are keyframes at most every ``1 / keyframe_hz`` s; the frontend runs on
every image):

- states X(j) (body pose), V(j) (world velocity), B(j) (IMU biases), world z-up, gravity (0,0,-g);
- a ``CombinedImuFactor`` from the IMU samples between keyframes j-1 and j
  (``PreintegratedCombinedMeasurements``, continuous-time covariances = the dataset's densities²);
- for each track seen at >= 2 keyframes inside the window: a new ``SmartProjectionPoseFactor``
  with all its observations in the window, replacing the one it had (removed in the same update),
  never one with measurements added in place; measurements are the frontend's points undistorted
  to normalised coordinates (the camera model's ``undistort``) with a unit ``Cal3_S2`` and
  ``body_P_sensor = T_body_cam``; sigma = ``pixel_sigma / f``;
- outliers: the frontend's RANSAC, then the smart factors' dynamic outlier rejection (a
  triangulation whose reprojection error exceeds ``outlier_px``) and landmark distance threshold;
- ``IncrementalFixedLagSmoother`` over ``lag_s`` seconds. A rebuilt factor only uses keyframes
  younger than ``lag_s - 1.5 / keyframe_hz``, so the factor it replaces never touches a key the
  smoother has marginalised.

Initialisation (``init``):

- ``rest``: the IMU up to the first image must look static (accelerometer norm within
  ``rest_accel_tol`` of g, gyro within ``rest_gyro_tol`` of its mean) and, as the IMU cannot tell
  rest from constant velocity, the tracks must barely move between the first two images (median
  disparity below ``rest_max_disparity_px``, checked by :meth:`Vio.check_static`, as OpenVINS's
  static initialiser uses disparity): attitude from the mean specific force (roll and pitch;
  yaw = 0), gyro bias = mean gyro, velocity 0.
- ``motion``: :mod:`vo_rl.vio.init_motion` (a closed-form visual-inertial linear solve over the
  keyframes of the last ``motion_window_s``, gyro bias, gravity refined on the sphere); the
  keyframes are held back until it succeeds, sliding by one keyframe at each refusal, and it gives
  up with one line after ``motion_max_wait_s`` (the motion too small to observe scale).
- ``auto`` (default): ``rest`` when the IMU looks static around the first image and the first
  pair of images barely moves, else ``motion``.
- ``gt``: pose and velocity from the ground truth at the first keyframe (uses ground truth and is
  reported as such; for comparisons only).

The estimate kept for each keyframe is the online one (right after its update).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vo_data.datasets.camera import CameraModel
from vo_data.datasets.sequence import ImuNoise
from vo_data.errors import UserError
from vo_rl.vio.init_motion import MotionInitConfig, NotObservable, gravity_attitude, initialise_from_motion

INITS = ("auto", "rest", "motion", "gt")
# ISAM2 factorisation and smart-factor linearisation per ``VioConfig.solver``. "qr" survives long
# IMU-only stretches (no features for longer than the window), where Cholesky on the Hessian form
# reports an indeterminate system; it costs about 2.3x per keyframe (docs/vio.md).
SOLVERS = {"qr": ("QR", "JACOBIAN_Q"), "cholesky": ("CHOLESKY", "HESSIAN")}


@dataclass(frozen=True)
class VioConfig:
    """Settings of the VIO (defaults tuned on the fixtures; see docs/vio.md)."""

    keyframe_hz: float = 10.0
    lag_s: float = 2.0
    pixel_sigma: float = 1.0
    outlier_px: float = 10.0
    landmark_max_m: float = 40.0
    min_track_keyframes: int = 2
    init: str = "auto"
    rest_window_s: float = 0.5
    rest_accel_tol: float = 0.3
    rest_gyro_tol: float = 0.05
    prior_velocity_sigma: float = 0.05
    prior_bias_accel_sigma: float = 0.1
    prior_bias_gyro_sigma: float = 0.01
    imu_noise_scale: float = 1.0
    integration_sigma: float = 1e-4
    rest_max_disparity_px: float = 0.3
    solver: str = "qr"
    motion_window_s: float = 1.0
    motion_max_wait_s: float = 5.0
    motion_prior_tilt_sigma: float = 0.02
    motion_prior_velocity_sigma: float = 0.1
    motion: MotionInitConfig = field(default_factory=MotionInitConfig)

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise UserError(f"solver {self.solver!r}; expected one of {tuple(SOLVERS)}")
        if self.init not in INITS:
            raise UserError(f"--init {self.init!r}; expected one of {INITS}")
        if self.motion_window_s * self.keyframe_hz < 3 or self.motion_max_wait_s < self.motion_window_s:
            raise UserError(f"motion_window_s {self.motion_window_s} / motion_max_wait_s {self.motion_max_wait_s}: "
                            "expected a window of at least 3 keyframes and a wait at least that long")
        if not (0 < self.keyframe_hz <= 100) or self.lag_s * self.keyframe_hz < 4:
            raise UserError(f"keyframe_hz {self.keyframe_hz} / lag_s {self.lag_s}: expected a window of "
                            "at least 4 keyframes")


@dataclass
class VioResult:
    """Online estimates at the keyframes, and what each update cost."""

    stamp_ns: np.ndarray
    T_world_body: np.ndarray
    velocity: np.ndarray
    step_s: np.ndarray
    n_smart: np.ndarray
    init: str
    notes: list[str] = field(default_factory=list)
    motion_init: object = None  # the init_motion.MotionInit of ``init = "motion"``


class Vio:
    """The estimator. Feed images with :meth:`add_frame` in order, then :meth:`result`.

    Args:
        camera: the camera model (its ``time_offset_s`` moves camera stamps onto the IMU clock).
        noise: IMU noise figures (continuous-time densities).
        imu_stamp_ns, gyro, accel: all IMU samples (N,), (N,3), (N,3).
        config: settings.
        gt: (stamp_ns, T_world_body, v_world or None) for ``init = "gt"``.
    """

    def __init__(self, camera: CameraModel, noise: ImuNoise, imu_stamp_ns: np.ndarray, gyro: np.ndarray,
                 accel: np.ndarray, config: VioConfig = VioConfig(), gt=None) -> None:
        import gtsam

        self.g = gtsam
        self.cfg = config
        self.camera = camera
        self.imu_t = np.asarray(imu_stamp_ns, np.int64)
        self.gyro = np.asarray(gyro, np.float64)
        self.accel = np.asarray(accel, np.float64)
        self.gt = gt
        self.offset_ns = int(round(camera.time_offset_s * 1e9))
        self.gravity = float(noise.gravity_m_s2)
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(noise.gravity_m_s2)
        sc = config.imu_noise_scale ** 2
        p.setAccelerometerCovariance(np.eye(3) * noise.accel_noise_density ** 2 * sc)
        p.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_density ** 2 * sc)
        p.setIntegrationCovariance(np.eye(3) * config.integration_sigma ** 2)
        p.setBiasAccCovariance(np.eye(3) * noise.accel_random_walk ** 2 * sc)
        p.setBiasOmegaCovariance(np.eye(3) * noise.gyro_random_walk ** 2 * sc)
        self.pim_params = p
        f = camera.max_focal_px
        self.K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
        self.body_P_cam = gtsam.Pose3(camera.T_body_cam_matrix)
        self.meas_noise = gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma / f)
        sp = gtsam.SmartProjectionParams()
        sp.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        factorization, linearization = SOLVERS[config.solver]
        sp.setLinearizationMode(getattr(gtsam.LinearizationMode, linearization))
        sp.setLandmarkDistanceThreshold(config.landmark_max_m)
        sp.setDynamicOutlierRejectionThreshold(config.outlier_px / f)
        sp.setRankTolerance(1e-9)
        self.smart_params = sp
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(0.01)
        ip.relinearizeSkip = 1
        ip.cacheLinearizedFactors = False
        ip.findUnusedFactorSlots = False
        ip.setFactorization(factorization)
        self.smoother = gtsam.IncrementalFixedLagSmoother(config.lag_s, ip)
        self.kf_t: list[int] = []          # keyframe stamps on the IMU clock, ns
        self.tracks: dict[int, list[tuple[int, np.ndarray]]] = {}
        self.factor_of: dict[int, int] = {}  # track id -> its smart factor's slot in the smoother
        self.state = None
        self.bias = None
        self.out_t: list[int] = []
        self.out_T: list[np.ndarray] = []
        self.out_v: list[np.ndarray] = []
        self.step_s: list[float] = []
        self.n_smart: list[int] = []
        self.notes: list[str] = []
        self.mode = config.init            # "auto" becomes "rest" or "motion" at the start
        self._pending: list[tuple[int, np.ndarray, np.ndarray]] = []  # keyframes before the initialisation
        self._first_kf_ns: int | None = None
        self._disparity: float | None = None
        self._motion_refusal: NotObservable | None = None
        self.init_info = None              # the MotionInit of a motion initialisation

    # ------------------------------------------------------------------ IMU
    def _preintegrate(self, t0: int, t1: int):
        """Preintegrated measurements over [t0, t1] ns (sample i held over [t_i, t_i+1])."""
        pim = self.g.PreintegratedCombinedMeasurements(self.pim_params, self.bias)
        t = self.imu_t
        i0 = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
        i1 = int(np.searchsorted(t, t1, side="left"))
        if i1 >= len(t) or t[i0] > t0:
            raise UserError(f"the IMU does not cover {t0}..{t1} ns; expected samples around every image")
        for i in range(i0, i1):
            a, b = max(int(t[i]), t0), min(int(t[i + 1]), t1)
            if b > a:
                pim.integrateMeasurement(self.accel[i], self.gyro[i], (b - a) * 1e-9)
        return pim

    # ------------------------------------------------------------------ initialisation
    def _gt_state(self, t_ns: int):
        g = self.g
        if self.gt is None:
            raise UserError("--init gt: the sequence has no ground truth")
        gt_t, gt_T, gt_v = self.gt
        j = int(np.argmin(np.abs(gt_t - t_ns)))
        if abs(int(gt_t[j]) - t_ns) > 20_000_000:
            raise UserError(f"--init gt: no ground truth within 20 ms of the first keyframe ({t_ns} ns); "
                            "ground truth starts later (pickup): expected --init rest, or a sequence "
                            "whose ground truth covers its start")
        if gt_v is not None:
            v = gt_v[j]
        else:
            k = min(max(j, 1), len(gt_t) - 2)
            v = (gt_T[k + 1, :3, 3] - gt_T[k - 1, :3, 3]) / ((gt_t[k + 1] - gt_t[k - 1]) * 1e-9)
        self.notes.append("initialised from ground truth (pose and velocity at the first keyframe)")
        return g.Pose3(gt_T[j]), np.asarray(v, np.float64), g.imuBias.ConstantBias(), (1e-3, 1e-3), self.cfg.prior_velocity_sigma

    def _rest_window(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(specific forces, gyro rates, largest deviation in |a| from g) around the first image."""
        cfg = self.cfg
        win = (self.imu_t >= t_ns - int(cfg.rest_window_s * 1e9)) & (self.imu_t <= t_ns)
        if win.sum() < 5:
            win = (self.imu_t >= t_ns) & (self.imu_t <= t_ns + int(cfg.rest_window_s * 1e9))
        f, w = self.accel[win], self.gyro[win]
        return f, w, float(np.abs(np.linalg.norm(f, axis=1) - self.gravity).max())

    def imu_static(self, t_ns: int) -> bool:
        """Whether the IMU looks static over ``rest_window_s`` before the first image."""
        _, w, da = self._rest_window(t_ns)
        return da <= self.cfg.rest_accel_tol and float(np.abs(w - w.mean(0)).max()) <= self.cfg.rest_gyro_tol

    def _rest_state(self, t_ns: int):
        g = self.g
        f, w, da = self._rest_window(t_ns)
        if not self.imu_static(t_ns):
            raise UserError(f"--init rest: the IMU is not static around the first image (|a| varies "
                            f"from g by {da:.2f} m/s^2); expected a sequence starting at rest, or --init "
                            "motion / auto")
        R = gravity_attitude(f.mean(0))
        bias = g.imuBias.ConstantBias(np.zeros(3), w.mean(0))
        self.notes.append(f"initialised from rest ({len(f)} IMU samples: gravity attitude, gyro bias)")
        return g.Pose3(g.Rot3(R), np.zeros(3)), np.zeros(3), bias, (1e-3, 1e-3), self.cfg.prior_velocity_sigma

    def _motion_state(self):
        """The motion initialiser over the pending keyframes of the last ``motion_window_s``;
        None (and the oldest dropped) while the window is short or does not observe the state."""
        g = self.g
        cfg = self.cfg
        t = [p[0] for p in self._pending]
        if t[-1] - t[0] < int(cfg.motion_window_s * 1e9) - 1_000_000:
            return None
        try:
            m = initialise_from_motion(np.array(t), [p[1] for p in self._pending], [p[2] for p in self._pending],
                                       self.imu_t, self.gyro, self.accel, self.camera.T_body_cam_matrix,
                                       self.camera.max_focal_px, self.gravity, cfg.motion)
        except NotObservable as e:
            self._motion_refusal = e
            self._pending.pop(0)  # slide: try again from the next keyframe
            if t[-1] - self._first_kf_ns > int(cfg.motion_max_wait_s * 1e9):
                self._refuse_motion()
            return None
        self.init_info = m
        self.notes.append(
            f"initialised from motion at {(t[0] - self._first_kf_ns) * 1e-9:.2f} s after the first image: "
            f"{m.keyframes} keyframes, {m.landmarks} landmarks, path {m.path_m:.2f} m +- "
            f"{m.scale_rel_std * 100:.1f} %, residual {m.rms_px:.2f} px, gyro bias "
            f"{np.array2string(m.bias_gyro_rad_s, precision=4)} rad/s, solve {m.solve_s * 1e3:.0f} ms")
        bias = g.imuBias.ConstantBias(np.zeros(3), m.bias_gyro_rad_s)
        # roll / pitch free enough for the smoother to correct the solve's gravity error (a 0.3 deg
        # tilt leaks 0.05 m/s^2 of gravity: decimetres in a few seconds); yaw is the gauge
        return (g.Pose3(g.Rot3(m.R_world_b0), np.zeros(3)), m.v_world_m_s, bias,
                (max(3 * m.tilt_sigma_rad, cfg.motion_prior_tilt_sigma), 1e-3),
                max(3 * m.velocity_sigma_m_s, cfg.motion_prior_velocity_sigma))

    def _refuse_motion(self, ended: bool = False) -> None:
        e = self._motion_refusal
        last = self._pending[-1][0] if self._pending else self._first_kf_ns
        span = (last - self._first_kf_ns) * 1e-9 if last is not None else 0.0
        where = (f"when the sequence ended {span:.1f} s after the first image" if ended
                 else f"within {self.cfg.motion_max_wait_s:g} s of the first image")
        why = e.reason if e else f"shorter than the {self.cfg.motion_window_s:g} s window"
        raise UserError(f"--init motion: not initialised {where}: the motion is too small to observe scale "
                        f"({why}); expected a start with acceleration and parallax, or --init rest for a "
                        "static start")

    def check_static(self, disparity_px: float) -> None:
        """The median track disparity between the first two images: ``init = "rest"`` refuses
        one above ``rest_max_disparity_px``; ``init = "auto"`` uses it to choose rest or motion."""
        self._disparity = float(disparity_px)
        if self.cfg.init == "rest" and disparity_px > self.cfg.rest_max_disparity_px:
            raise UserError(f"--init rest: the camera is not static at the start (median disparity "
                            f"{disparity_px:.1f} px between the first two images > "
                            f"{self.cfg.rest_max_disparity_px:g} px); expected a sequence starting at "
                            "rest, or --init motion / auto")

    def _initial_state(self):
        """(pose, velocity, bias, (tilt, yaw) sigmas rad, velocity sigma) at ``self._pending[0]``, or None
        while the initialisation waits for more keyframes (auto, motion)."""
        t0 = self._pending[0][0]
        mode = self.mode
        if mode == "auto":
            if not self.imu_static(t0):
                mode = "motion"
            elif self._disparity is None:
                return None  # the first pair of images decides
            else:
                mode = "rest" if self._disparity <= self.cfg.rest_max_disparity_px else "motion"
            self.mode = mode
            self.notes.append(f"--init auto chose {mode} (IMU {'static' if self.imu_static(t0) else 'moving'}"
                              + (f", first-pair disparity {self._disparity:.2f} px)" if self._disparity is not None else ")"))
        if mode == "gt":
            return self._gt_state(t0)
        if mode == "rest":
            return self._rest_state(t0)
        return self._motion_state()

    # ------------------------------------------------------------------ frames
    def add_frame(self, cam_stamp_ns: int, ids: np.ndarray, pts_px: np.ndarray) -> bool:
        """One image's live tracks (ids, distorted pixels). Returns True when it became a keyframe.

        Until the initialisation succeeds, keyframes are held back; then they are processed in
        order (their estimates are those right after their own update, as always)."""
        cfg = self.cfg
        t_ns = int(cam_stamp_ns) + self.offset_ns
        last = self.kf_t[-1] if self.kf_t else (self._pending[-1][0] if self._pending else None)
        if last is not None and t_ns - last < int(1e9 / cfg.keyframe_hz) - 1_000_000:
            return False
        norm = self.camera.undistort(pts_px) if len(pts_px) else np.zeros((0, 2))
        ids = np.asarray(ids, np.int64)
        if self.state is not None:
            self._process(t_ns, ids, norm)
            return True
        if self._first_kf_ns is None:
            self._first_kf_ns = t_ns
        self._pending.append((t_ns, ids, norm))
        init = self._initial_state()
        if init is None:
            return True
        pending, self._pending = self._pending, []
        self._process(*pending[0], init=init)
        for kf in pending[1:]:
            self._process(*kf)
        return True

    def _process(self, t_ns: int, ids: np.ndarray, norm: np.ndarray, init=None) -> None:
        from gtsam.symbol_shorthand import B, V, X

        g = self.g
        cfg = self.cfg
        t_start = time.perf_counter()
        j = len(self.kf_t)
        new_f, new_v = g.NonlinearFactorGraph(), g.Values()
        stamps = {}
        if j == 0:
            pose, vel, bias, (tilt_sigma, yaw_sigma), vel_sigma = init
            self.bias = bias
            # the rotation prior in the world frame (roll, pitch: tilt; yaw), moved into the body
            # frame of Pose3's tangent space (R_true = R Exp(d), so d_world = R d)
            R = pose.rotation().matrix()
            cov = np.zeros((6, 6))
            cov[:3, :3] = R.T @ np.diag([tilt_sigma ** 2, tilt_sigma ** 2, yaw_sigma ** 2]) @ R
            cov[3:, 3:] = np.eye(3) * 1e-6
            new_f.add(g.PriorFactorPose3(X(0), pose, g.noiseModel.Gaussian.Covariance(cov)))
            new_f.add(g.PriorFactorVector(V(0), vel, g.noiseModel.Isotropic.Sigma(3, vel_sigma)))
            new_f.add(g.PriorFactorConstantBias(B(0), bias, g.noiseModel.Diagonal.Sigmas(np.array(
                [cfg.prior_bias_accel_sigma] * 3 + [cfg.prior_bias_gyro_sigma] * 3))))
            self.state = g.NavState(pose, vel)
        else:
            pim = self._preintegrate(self.kf_t[-1], t_ns)
            new_f.add(g.CombinedImuFactor(X(j - 1), V(j - 1), X(j), V(j), B(j - 1), B(j), pim))
            self.state = pim.predict(self.state, self.bias)
        new_v.insert(X(j), self.state.pose())
        new_v.insert(V(j), self.state.velocity())
        new_v.insert(B(j), self.bias)
        t_s = t_ns * 1e-9
        stamps.update({X(j): t_s, V(j): t_s, B(j): t_s})
        self.kf_t.append(t_ns)

        # tracks: record this keyframe's observations, rebuild the factors of the tracks seen now
        seen = set()
        for tid, xy in zip(np.asarray(ids, np.int64).tolist(), norm):
            self.tracks.setdefault(tid, []).append((j, np.asarray(xy, np.float64)))
            seen.add(tid)
        for tid in [t for t in self.tracks if t not in seen]:  # ended: its last factor stays
            del self.tracks[tid]
            self.factor_of.pop(tid, None)
        window_ns = int((cfg.lag_s - 1.5 / cfg.keyframe_hz) * 1e9)
        oldest = next(k for k, tk in enumerate(self.kf_t) if tk >= t_ns - window_ns)
        remove, added = [], []
        for tid in sorted(seen):
            obs = [(k, xy) for k, xy in self.tracks[tid] if k >= oldest]
            self.tracks[tid] = obs
            if len(obs) < cfg.min_track_keyframes:
                continue
            f = g.SmartProjectionPoseFactorCal3_S2(self.meas_noise, self.K, self.body_P_cam, self.smart_params)
            for k, xy in obs:
                f.add(g.Point2(*xy), X(k))
            if tid in self.factor_of:
                remove.append(self.factor_of.pop(tid))
            new_f.add(f)
            added.append(tid)
        self.smoother.update(new_f, new_v, stamps, remove)
        idx = list(self.smoother.getISAM2Result().getNewFactorsIndices())
        for tid, slot in zip(added, idx[len(idx) - len(added):]):
            self.factor_of[tid] = slot
        est = self.smoother.calculateEstimate()
        pose = est.atPose3(X(j))
        vel = est.atVector(V(j))
        self.bias = est.atConstantBias(B(j))
        self.state = g.NavState(pose, vel)
        self.out_t.append(t_ns)
        self.out_T.append(pose.matrix())
        self.out_v.append(np.asarray(vel))
        self.step_s.append(time.perf_counter() - t_start)
        self.n_smart.append(len(added))

    def result(self) -> VioResult:
        """The online keyframe estimates, stamped on the IMU clock (the ground truth's).

        Raises:
            UserError: the sequence ended before the initialisation succeeded."""
        if self.state is None:
            if self.mode == "motion":
                self._refuse_motion(ended=True)
            raise UserError(f"--init {self.cfg.init}: the sequence ended before the VIO could initialise "
                            f"({len(self._pending)} keyframe(s)); expected a longer sequence")
        return VioResult(np.asarray(self.out_t, np.int64), np.asarray(self.out_T).reshape(-1, 4, 4),
                         np.asarray(self.out_v).reshape(-1, 3), np.asarray(self.step_s),
                         np.asarray(self.n_smart), self.mode, list(self.notes), self.init_info)

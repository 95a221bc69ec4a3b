"""Smooth random camera trajectories, defined for every time t (so any rate or pose list renders).

The position runs along a closed loop ``p(theta) = c + sum_k A_k cos(k theta) + B_k sin(k theta)``
(a few Fourier harmonics, scaled into the room) at a speed that varies smoothly between slow and
fast stretches: ``v(t) = v_mean (1 + sum_j a_j sin(w_j t + phi_j))`` with ``sum |a_j| < 1``, whose
arc length ``s(t)`` is integrated in closed form. The camera looks at the loop point
``lookahead_m`` further along (horizontal direction only), turned by a smooth yaw wander, pitched and
rolled by small smooth sinusoids: a look-at of a target that moves smoothly ahead of the camera.
Looking at a chord rather than along the tangent keeps the turn rate bounded in tight curves. Poses are NED body poses
(x forward, y right, z down); :meth:`Trajectory.pose_at` gives OpenCV-axes camera poses.

Hard trajectories (:class:`HardTrajectoryParams`, ``vo-data synth --difficulty hard``) add drone-like
manoeuvres on top: :class:`Bursts` of fast yaw / pitch / roll excursions (a look-around that
goes and comes back, up to several rad/s) and speed dashes, periodic smooth bumps whose
integral (for the arc length) is closed-form too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from vo_data.geometry import ned_body_to_opencv, se3

ARC_SAMPLES = 4096
MAX_TURN_RAD_PER_M = 0.8
LOOP_DRAWS = 1000  # loops drawn per room before the room itself is redrawn


@dataclass(frozen=True)
class Sinusoids:
    """``f(t) = sum_j amp_j sin(omega_j t + phase_j)``; amplitudes unitless or radians, omega in rad/s."""

    amp: tuple[float, ...]
    omega: tuple[float, ...]
    phase: tuple[float, ...]

    def value(self, t: np.ndarray) -> np.ndarray:
        """f(t) for (N,) times in seconds."""
        t = np.asarray(t, dtype=np.float64)[..., None]
        return (np.asarray(self.amp) * np.sin(np.asarray(self.omega) * t + np.asarray(self.phase))).sum(-1)

    def integral(self, t: np.ndarray) -> np.ndarray:
        """Integral of f from 0 to t, in closed form."""
        t = np.asarray(t, dtype=np.float64)[..., None]
        a, w, p = np.asarray(self.amp), np.asarray(self.omega), np.asarray(self.phase)
        return (a / w * (np.cos(p) - np.cos(w * t + p))).sum(-1)


def random_sinusoids(rng: np.random.Generator, n: int, total_amp: float, period_s: tuple[float, float],
                     ) -> Sinusoids:
    """``n`` sinusoids whose amplitudes sum to ``total_amp``, periods uniform in ``period_s``."""
    amp = rng.dirichlet(np.ones(n)) * total_amp
    omega = 2 * np.pi / rng.uniform(*period_s, size=n)
    phase = rng.uniform(0, 2 * np.pi, size=n)
    return Sinusoids(tuple(map(float, amp)), tuple(map(float, omega)), tuple(map(float, phase)))


@dataclass(frozen=True)
class Bursts:
    """Periodic smooth bumps: ``f(t) = sum_k amp_k b((t mod period_s - start_k) / dur_k)`` with
    ``b(x) = sin(pi x)**4`` on [0, 1] and 0 elsewhere (zero value, slope and curvature at both ends,
    so f is C2; its peak slope is about 4.08 amp / dur). Every bump lies inside one period.
    """

    period_s: float
    start_s: tuple[float, ...]
    dur_s: tuple[float, ...]
    amp: tuple[float, ...]

    def _x(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=np.float64)
        n = np.floor(t / self.period_s)
        r = (t - n * self.period_s)[..., None]
        return n, np.clip((r - np.asarray(self.start_s)) / np.asarray(self.dur_s), 0.0, 1.0)

    def value(self, t: np.ndarray) -> np.ndarray:
        """f(t) for times in seconds (any shape)."""
        _, x = self._x(t)
        return (np.asarray(self.amp) * np.sin(np.pi * x) ** 4).sum(-1)

    def integral(self, t: np.ndarray) -> np.ndarray:
        """Integral of f from 0 to t, in closed form (sin^4 = 3/8 - cos 2u / 2 + cos 4u / 8)."""
        n, x = self._x(t)
        a, d = np.asarray(self.amp), np.asarray(self.dur_s)
        part = 3 * x / 8 - np.sin(2 * np.pi * x) / (4 * np.pi) + np.sin(4 * np.pi * x) / (32 * np.pi)
        return n * (a * d).sum() * 3 / 8 + (a * d * part).sum(-1)


def random_bursts(rng: np.random.Generator, n: int, period_s: float, amp: tuple[float, float],
                  dur_s: tuple[float, float], signed: bool = True) -> Bursts:
    """``n`` bumps at non-overlapping random times of one ``period_s``, amplitudes uniform in
    ``amp`` (random sign when ``signed``), durations uniform in ``dur_s``."""
    dur = rng.uniform(*dur_s, size=n)
    gaps = rng.dirichlet(np.ones(n + 1)) * max(period_s - dur.sum(), 0.0)
    start = np.cumsum(gaps[:n]) + np.concatenate([[0.0], np.cumsum(dur)[:-1]])
    a = rng.uniform(*amp, size=n) * (np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0) if signed else 1.0)
    return Bursts(float(period_s), tuple(map(float, start)), tuple(map(float, dur)), tuple(map(float, a)))


@dataclass(frozen=True)
class TrajectoryParams:
    """Everything that defines a trajectory.

    Attributes:
        center: (3,) NED loop centre (metres).
        cos_coef, sin_coef: (K,3) Fourier coefficients A_k, B_k of the loop (metres).
        speed_mean_mps: mean speed along the loop.
        speed: relative speed variation (amplitudes sum below 1, so the speed stays positive).
        yaw_rad, pitch_rad, roll_rad: smooth attitude wander (radians) added to the direction of
            travel (yaw), to ``pitch_bias_rad`` (pitch, positive nose up), and to zero (roll).
    """

    center: tuple[float, float, float]
    cos_coef: tuple[tuple[float, float, float], ...]
    sin_coef: tuple[tuple[float, float, float], ...]
    speed_mean_mps: float
    speed: Sinusoids
    yaw_rad: Sinusoids
    pitch_rad: Sinusoids
    roll_rad: Sinusoids
    pitch_bias_rad: float = -0.1
    lookahead_m: float = 2.0


@dataclass(frozen=True)
class HardTrajectoryParams(TrajectoryParams):
    """A hard trajectory: :class:`TrajectoryParams` plus manoeuvres.

    Attributes:
        speed_bursts: speed dashes, relative to ``speed_mean_mps`` (added to the speed).
        yaw_bursts, pitch_bursts, roll_bursts: fast attitude excursions (radians), added to the
            smooth wander.
    """

    speed_bursts: Bursts | None = None
    yaw_bursts: Bursts | None = None
    pitch_bursts: Bursts | None = None
    roll_bursts: Bursts | None = None


class Trajectory:
    """A camera trajectory: ``pose_at(t)`` for any time ``t`` in seconds (it loops forever)."""

    def __init__(self, params: TrajectoryParams) -> None:
        self.params = params
        self._A = np.asarray(params.cos_coef, dtype=np.float64)
        self._B = np.asarray(params.sin_coef, dtype=np.float64)
        self._k = np.arange(1, self._A.shape[0] + 1, dtype=np.float64)
        theta = np.linspace(0.0, 2 * np.pi, ARC_SAMPLES + 1)
        speed = np.linalg.norm(self.loop_derivative(theta), axis=-1)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(theta))])
        self.perimeter_m = float(s[-1])
        # theta(s) = 2 pi s / P + g(s) with g periodic, so the arc-length map is smooth across the seam
        g = theta - 2 * np.pi * s / self.perimeter_m
        g[-1] = g[0]
        self._g = CubicSpline(s, g, bc_type="periodic")

    def loop_point(self, theta: np.ndarray) -> np.ndarray:
        """(...,3) NED loop position at loop parameter theta (radians)."""
        kt = np.asarray(theta, dtype=np.float64)[..., None] * self._k
        return np.asarray(self.params.center) + np.cos(kt) @ self._A + np.sin(kt) @ self._B

    def loop_derivative(self, theta: np.ndarray) -> np.ndarray:
        """(...,3) d p / d theta."""
        kt = np.asarray(theta, dtype=np.float64)[..., None] * self._k
        return (-np.sin(kt) * self._k) @ self._A + (np.cos(kt) * self._k) @ self._B

    def arc_length(self, t: np.ndarray) -> np.ndarray:
        """Distance travelled along the loop by time t (metres)."""
        t = np.asarray(t, dtype=np.float64)
        rel = t + self.params.speed.integral(t)
        dash = getattr(self.params, "speed_bursts", None)
        if dash is not None:
            rel = rel + dash.integral(t)
        return self.params.speed_mean_mps * rel

    def speed_mps(self, t: np.ndarray) -> np.ndarray:
        """Speed along the loop at time t."""
        rel = 1.0 + self.params.speed.value(t)
        dash = getattr(self.params, "speed_bursts", None)
        if dash is not None:
            rel = rel + dash.value(t)
        return self.params.speed_mean_mps * rel

    def _burst(self, name: str, t: np.ndarray) -> np.ndarray | float:
        b = getattr(self.params, name, None)
        return 0.0 if b is None else b.value(t)

    def theta_of_arc(self, s_m: np.ndarray) -> np.ndarray:
        """Loop parameter at arc length s_m (any real; the loop repeats every perimeter)."""
        s = np.mod(s_m, self.perimeter_m)
        return 2 * np.pi * s / self.perimeter_m + self._g(s)

    def theta_at(self, t: np.ndarray) -> np.ndarray:
        """Loop parameter reached at time t."""
        return self.theta_of_arc(self.arc_length(t))

    def heading_of_arc(self, s_m: np.ndarray) -> np.ndarray:
        """Yaw (rad, NED: 0 north, +pi/2 east) of the horizontal chord from s_m to s_m + lookahead."""
        a = self.loop_point(self.theta_of_arc(s_m))
        b = self.loop_point(self.theta_of_arc(np.asarray(s_m) + self.params.lookahead_m))
        return np.arctan2(b[..., 1] - a[..., 1], b[..., 0] - a[..., 0])

    def position_at(self, t: np.ndarray) -> np.ndarray:
        """(...,3) NED camera position at time t."""
        return self.loop_point(self.theta_at(t))

    def body_pose_at(self, t: np.ndarray) -> np.ndarray:
        """(...,4,4) camera-to-world poses with NED body axes (what a TartanAir pose file holds)."""
        t = np.asarray(t, dtype=np.float64)
        s = self.arc_length(t)
        p = self.params
        yaw = self.heading_of_arc(s) + p.yaw_rad.value(t) + self._burst("yaw_bursts", t)
        pitch = p.pitch_bias_rad + p.pitch_rad.value(t) + self._burst("pitch_bursts", t)
        roll = p.roll_rad.value(t) + self._burst("roll_bursts", t)
        euler = np.stack(np.broadcast_arrays(yaw, pitch, roll), axis=-1).reshape(-1, 3)
        R = Rotation.from_euler("ZYX", euler).as_matrix().reshape(t.shape + (3, 3))
        return se3(R, self.loop_point(self.theta_of_arc(s)))

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """(...,4,4) ``T_world_cam``: camera-to-world, OpenCV camera axes, NED world."""
        return ned_body_to_opencv(self.body_pose_at(t))


@dataclass(frozen=True)
class MotionRanges:
    """The ranges :func:`sample_trajectory_params` draws a trajectory's motion from (amplitudes are
    the sums over a sinusoid group, periods uniform in the range)."""

    speed_mean_mps: tuple[float, float] = (0.6, 1.0)
    speed_amp: float = 0.85
    speed_period_s: tuple[float, float] = (4.0, 14.0)
    yaw_amp_rad: float = 0.5
    yaw_period_s: tuple[float, float] = (3.0, 10.0)
    pitch_amp_rad: float = 0.25
    pitch_period_s: tuple[float, float] = (4.0, 12.0)
    roll_amp_rad: float = 0.08
    roll_period_s: tuple[float, float] = (3.0, 9.0)
    pitch_bias_rad: tuple[float, float] = (-0.2, 0.0)
    lookahead_m: tuple[float, float] = (1.5, 3.0)


#: The easy fixtures' motion (``Data_easy``).
EASY_MOTION = MotionRanges()


class LoopDrawError(RuntimeError):
    """No loop of the room passed the turn-rate bound within the allowed draws."""


def sample_trajectory_params(rng: np.random.Generator, room_min: np.ndarray, room_max: np.ndarray,
                             wall_margin_m: float = 0.8, floor_margin_m: float = 0.6,
                             ceiling_margin_m: float = 0.5, harmonics: int = 3,
                             max_turn_rad_per_m: float = MAX_TURN_RAD_PER_M,
                             draws: int = LOOP_DRAWS, motion: MotionRanges = EASY_MOTION,
                             ) -> TrajectoryParams:
    """Random trajectory parameters whose loop stays ``*_margin_m`` inside the room.

    Loops whose look-at heading turns faster than ``max_turn_rad_per_m`` somewhere (tight curves
    would spin the camera far beyond what a KLT tracker can follow) are redrawn, up to ``draws``
    times; then :class:`LoopDrawError` (some rooms rarely admit one: the caller redraws the room,
    :func:`vo_data.synth.fixture.fixture`).
    """
    room_min = np.asarray(room_min, dtype=np.float64)
    room_max = np.asarray(room_max, dtype=np.float64)
    lo = room_min + [wall_margin_m, wall_margin_m, ceiling_margin_m]
    hi = room_max - [wall_margin_m, wall_margin_m, floor_margin_m]
    k = np.arange(1, harmonics + 1, dtype=np.float64)[:, None]
    theta = np.linspace(0, 2 * np.pi, 1024, endpoint=False)
    for _ in range(draws):
        A = rng.normal(size=(harmonics, 3)) / k**1.5
        B = rng.normal(size=(harmonics, 3)) / k**1.5
        kt = theta[:, None] * k[:, 0]
        pts = np.cos(kt) @ A + np.sin(kt) @ B
        extent = pts.max(0) - pts.min(0)
        fill = np.array([rng.uniform(0.6, 0.95), rng.uniform(0.6, 0.95), rng.uniform(0.3, 0.9)])
        scale = (hi - lo) * fill / np.maximum(extent, 1e-9)
        A, B, pts = A * scale, B * scale, pts * scale
        slack = (hi - lo) - (pts.max(0) - pts.min(0))
        center = lo - pts.min(0) + rng.uniform(0, 1, size=3) * slack
        params = TrajectoryParams(
            center=tuple(map(float, center)),
            cos_coef=tuple(tuple(map(float, r)) for r in A),
            sin_coef=tuple(tuple(map(float, r)) for r in B),
            speed_mean_mps=float(rng.uniform(*motion.speed_mean_mps)),
            speed=random_sinusoids(rng, 3, motion.speed_amp, motion.speed_period_s),
            yaw_rad=random_sinusoids(rng, 3, motion.yaw_amp_rad, motion.yaw_period_s),
            pitch_rad=random_sinusoids(rng, 2, motion.pitch_amp_rad, motion.pitch_period_s),
            roll_rad=random_sinusoids(rng, 2, motion.roll_amp_rad, motion.roll_period_s),
            pitch_bias_rad=float(rng.uniform(*motion.pitch_bias_rad)),
            lookahead_m=float(rng.uniform(*motion.lookahead_m)),
        )
        traj = Trajectory(params)
        s = np.linspace(0, traj.perimeter_m, 2048, endpoint=False)
        turn = np.abs(np.angle(np.exp(1j * np.diff(traj.heading_of_arc(s), append=traj.heading_of_arc(s[:1])))))
        if turn.max() / (s[1] - s[0]) <= max_turn_rad_per_m:
            return params
    raise LoopDrawError(f"no loop within {max_turn_rad_per_m} rad/m of turn in {draws} draws")

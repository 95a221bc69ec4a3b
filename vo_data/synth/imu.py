"""A camera + IMU rig moving along a fixture trajectory, and its synthetic IMU.

The rig's body (IMU) frame follows the fixture camera through the dataset's extrinsics:
``T_world_body(t) = T_world_ned @ T_ned_cam(t) @ inv(T_body_cam)``, where the dataset world is
z-up (x north, y west, z up: ``T_world_ned = diag(1, -1, -1)``) so gravity is ``(0, 0, -g)``.

The IMU is differentiated from the continuous-time trajectory (not from sampled poses): 4th-order
central differences with step :data:`DIFF_STEP_S` of the position (acceleration) and of
``phi(s) = log(R(t)^T R(t + s))`` (body angular rate, ``phi'(0) = omega_body``). Their error is
measured in tests/test_datasets.py against independent differences of the written ground truth.

- gyro = omega_body + b_g + n_g, accel = R^T (a_world - g_world) + b_a + n_a;
- n ~ N(0, (density * sqrt(rate))^2) per sample, the biases a random walk with
  ``b_{k+1} = b_k + random_walk * sqrt(dt) * N(0, 1)`` (the discrete forms of the continuous
  densities the dataset's yaml gives), from a seeded generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vo_data.datasets.camera import CameraModel
from vo_data.datasets.sequence import ImuNoise
from vo_data.geometry import invert_se3
from vo_data.synth.fixture import Fixture

DIFF_STEP_S = 2e-3
T_WORLD_NED = np.diag([1.0, -1.0, -1.0, 1.0])


RAMP_S = 1.0


def rest_warp(t_s: np.ndarray, rest_s: float, ramp_s: float = RAMP_S) -> np.ndarray:
    """Trajectory time for clock time t: 0 while at rest (t < rest_s), then a C3 ramp-up of
    ``ramp_s`` seconds (its rate is the quintic smoothstep, 0 -> 1), then ``t - rest_s - ramp_s/2``.
    ``rest_s = 0`` is the identity (the rig moves from the first sample)."""
    t = np.asarray(t_s, dtype=np.float64)
    if rest_s <= 0:
        return t
    x = np.clip((t - rest_s) / ramp_s, 0.0, 1.0)
    ramp = ramp_s * x**4 * (x * x - 3 * x + 2.5)
    return np.where(t >= rest_s + ramp_s, t - rest_s - ramp_s / 2, ramp)


@dataclass(frozen=True)
class Rig:
    """A fixture trajectory carried by a camera + IMU rig (optionally at rest for ``rest_s``
    seconds first, then accelerating smoothly onto the trajectory)."""

    fixture: Fixture
    camera: CameraModel
    gravity_m_s2: float = 9.81
    rest_s: float = 0.0

    def T_ned_cam_at(self, t_s: np.ndarray) -> np.ndarray:
        """(...,4,4) the fixture renderer's camera pose (NED world) at clock times t_s."""
        return self.fixture.pose_at(rest_warp(t_s, self.rest_s))

    def T_world_cam(self, t_s: np.ndarray) -> np.ndarray:
        """(...,4,4) camera -> dataset world (z-up) at times t_s (seconds from the start)."""
        return T_WORLD_NED @ self.T_ned_cam_at(t_s)

    def T_world_body(self, t_s: np.ndarray) -> np.ndarray:
        """(...,4,4) body (IMU) -> dataset world."""
        return self.T_world_cam(t_s) @ invert_se3(self.camera.T_body_cam_matrix)

    def kinematics(self, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """(omega_body (N,3) rad/s, specific force (N,3) m/s^2 in the body frame, v_world (N,3) m/s)
        at times t_s, noise- and bias-free."""
        t = np.asarray(t_s, dtype=np.float64).ravel()
        h = DIFF_STEP_S
        steps = (-2, -1, 1, 2)
        T0 = self.T_world_body(t)
        Ts = {k: self.T_world_body(t + k * h) for k in steps}
        p = {k: Ts[k][:, :3, 3] for k in steps}
        p0 = T0[:, :3, 3]
        vel = (-p[2] + 8 * p[1] - 8 * p[-1] + p[-2]) / (12 * h)
        acc = (-p[2] + 16 * p[1] - 30 * p0 + 16 * p[-1] - p[-2]) / (12 * h * h)
        R0 = T0[:, :3, :3]
        R0t = np.swapaxes(R0, 1, 2)
        phi = {k: Rotation.from_matrix(R0t @ Ts[k][:, :3, :3]).as_rotvec() for k in steps}
        omega = (-phi[2] + 8 * phi[1] - 8 * phi[-1] + phi[-2]) / (12 * h)
        g_world = np.array([0.0, 0.0, -self.gravity_m_s2])
        f_body = np.einsum("nji,nj->ni", R0, acc - g_world)
        return omega, f_body, vel


@dataclass(frozen=True)
class ImuSamples:
    """Synthetic IMU readings and the biases that went into them, at ``t_s``."""

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    bias_gyro: np.ndarray
    bias_accel: np.ndarray


def synth_imu(rig: Rig, t_s: np.ndarray, noise: ImuNoise | None, rng: np.random.Generator,
              bias_gyro0: np.ndarray | None = None, bias_accel0: np.ndarray | None = None) -> ImuSamples:
    """IMU readings at the (uniformly spaced) times ``t_s``; ``noise`` None gives exact readings."""
    t = np.asarray(t_s, dtype=np.float64)
    omega, f_body, _ = rig.kinematics(t)
    n = len(t)
    bg = np.zeros((n, 3)) + (0.0 if bias_gyro0 is None else np.asarray(bias_gyro0))
    ba = np.zeros((n, 3)) + (0.0 if bias_accel0 is None else np.asarray(bias_accel0))
    if noise is None:
        return ImuSamples(t, omega + bg, f_body + ba, bg, ba)
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0
    walk_g = rng.standard_normal((n, 3)) * noise.gyro_random_walk * np.sqrt(dt)
    walk_a = rng.standard_normal((n, 3)) * noise.accel_random_walk * np.sqrt(dt)
    walk_g[0] = walk_a[0] = 0.0
    bg = bg + np.cumsum(walk_g, axis=0)
    ba = ba + np.cumsum(walk_a, axis=0)
    white_g = rng.standard_normal((n, 3)) * noise.gyro_noise_density / np.sqrt(dt)
    white_a = rng.standard_normal((n, 3)) * noise.accel_noise_density / np.sqrt(dt)
    return ImuSamples(t, omega + bg + white_g, f_body + ba + white_a, bg, ba)

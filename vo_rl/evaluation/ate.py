"""Absolute trajectory error: associate by time, align with SE(3) Umeyama, RMSE of the positions.

Written here (not taken from evo, which is GPL-3.0 and ~360 MB of dependencies) and checked
against evo 1.38's ``align`` + ``APE(translation_part)`` in tests/vo_rl/evaluation/test_ate.py
when evo is installed.

Umeyama (IEEE PAMI 13(4), 1991), without scale: for matched positions ``est_i``, ``ref_i`` with
means ``mu_e``, ``mu_r``, ``Sigma = (1/n) sum (ref_i - mu_r)(est_i - mu_e)^T = U D V^T``,
``S = diag(1, 1, det(U) det(V))``, ``R = U S V^T``, ``t = mu_r - R mu_e``; ``ATE = sqrt(mean
||ref_i - (R est_i + t)||^2)``. With scale (Sim(3)): ``s = trace(D S) / var(est)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo_data import atomic
from vo_data.errors import UserError
from vo_data.geometry import xyz_quat_from_pose


@dataclass(frozen=True)
class Alignment:
    """``ref ~ s R est + t``."""

    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        return self.s * np.asarray(xyz) @ self.R.T + self.t


def umeyama(est_xyz: np.ndarray, ref_xyz: np.ndarray, with_scale: bool = False) -> Alignment:
    """The least-squares rigid (or similarity) transform taking ``est_xyz`` onto ``ref_xyz`` (N,3)."""
    est, ref = np.asarray(est_xyz, np.float64), np.asarray(ref_xyz, np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 3 or len(est) < 3:
        raise ValueError(f"need two (N,3) position arrays with N >= 3, got {est.shape} and {ref.shape}")
    mu_e, mu_r = est.mean(0), ref.mean(0)
    de, dr = est - mu_e, ref - mu_r
    U, D, Vt = np.linalg.svd(dr.T @ de / len(est))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (de ** 2).sum(1).mean()) if with_scale else 1.0
    return Alignment(R, mu_r - s * R @ mu_e, s)


def associate(t_est_ns: np.ndarray, t_ref_ns: np.ndarray, max_diff_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_est, i_ref) matching each estimate to the nearest reference stamp within
    ``max_diff_ns`` (both sorted int64 nanoseconds)."""
    t_est, t_ref = np.asarray(t_est_ns, np.int64), np.asarray(t_ref_ns, np.int64)
    j = np.clip(np.searchsorted(t_ref, t_est), 1, len(t_ref) - 1)
    left_closer = np.abs(t_est - t_ref[j - 1]) <= np.abs(t_ref[j] - t_est)
    j = np.where(left_closer, j - 1, j)
    ok = np.abs(t_ref[j] - t_est) <= max_diff_ns
    return np.nonzero(ok)[0], j[ok]


@dataclass(frozen=True)
class AteResult:
    """``rmse_m`` (translation RMSE after alignment), per-pose errors, the alignment, the matches."""

    rmse_m: float
    errors_m: np.ndarray
    alignment: Alignment
    i_est: np.ndarray
    i_ref: np.ndarray


def ate(t_est_ns, est_xyz, t_ref_ns, ref_xyz, max_diff_ns: int = 10_000_000,
        with_scale: bool = False) -> AteResult:
    """ATE of an estimated trajectory against ground truth (positions, stamps in int64 ns)."""
    i, j = associate(t_est_ns, t_ref_ns, max_diff_ns)
    if len(i) < 3:
        raise UserError(f"only {len(i)} estimated poses lie within {max_diff_ns / 1e6:g} ms of a "
                        "ground-truth stamp; expected at least 3 to align")
    est, ref = np.asarray(est_xyz)[i], np.asarray(ref_xyz)[j]
    al = umeyama(est, ref, with_scale)
    err = np.linalg.norm(ref - al.apply(est), axis=1)
    return AteResult(float(np.sqrt((err ** 2).mean())), err, al, i, j)


def write_tum(path: str | Path, stamp_ns: np.ndarray, T_world_body: np.ndarray) -> Path:
    """A TUM-format trajectory ``timestamp[s] tx ty tz qx qy qz qw`` (stamps printed exactly
    from the integer nanoseconds)."""
    xyz, q = xyz_quat_from_pose(np.asarray(T_world_body))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ns, p, qq in zip(np.asarray(stamp_ns, np.int64), xyz, q):
        ns = int(ns)
        lines.append(f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d} " + " ".join(repr(float(v)) for v in (*p, *qq)))
    return atomic.write_text(path, "\n".join(lines) + "\n")

"""ATE: our Umeyama alignment and RMSE against a known transform and against an independent
Kabsch alignment (scipy's ``Rotation.align_vectors``), TUM output parsed back with plain numpy,
nearest-stamp association."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vo_data.geometry import se3
from vo_rl.evaluation.ate import associate, ate, umeyama, write_tum


def _trajectory(n: int = 300):
    t = np.arange(n) * 0.05
    xyz = np.c_[np.cos(t), np.sin(0.7 * t), 0.1 * t]
    return t, xyz


def test_umeyama_recovers_a_known_rigid_transform():
    _, xyz = _trajectory()
    G = Rotation.from_euler("zyx", [0.7, 0.1, -0.2]).as_matrix()
    moved = xyz @ G.T + [1.0, 2.0, 3.0]
    al = umeyama(xyz, moved)
    np.testing.assert_allclose(al.R, G, atol=1e-12)
    np.testing.assert_allclose(al.t, [1, 2, 3], atol=1e-12)
    assert al.s == 1.0
    sim = umeyama(xyz, 2.5 * moved, with_scale=True)
    assert sim.s == pytest.approx(2.5, rel=1e-12)
    # a reflection is never returned: det(R) = +1 even for planar data
    flat = xyz.copy()
    flat[:, 2] = 0
    assert np.linalg.det(umeyama(flat, flat[:, [1, 0, 2]]).R) == pytest.approx(1.0)


def test_ate_matches_an_independent_alignment():
    t, xyz = _trajectory()
    G = Rotation.from_euler("zyx", [0.7, 0.1, -0.2])
    noise = np.random.default_rng(0).normal(0, 0.01, xyz.shape)
    est_xyz = G.apply(xyz) + [1, 2, 3] + noise
    # Kabsch through scipy: the rotation taking centred estimates onto centred ground truth
    r, _ = Rotation.align_vectors(xyz - xyz.mean(0), est_xyz - est_xyz.mean(0))
    aligned = r.apply(est_xyz - est_xyz.mean(0)) + xyz.mean(0)
    theirs = float(np.sqrt(np.mean(np.sum((aligned - xyz) ** 2, axis=1))))
    t_ns = np.round(t * 1e9).astype(np.int64)
    ours = ate(t_ns + 2_000_000, est_xyz, t_ns, xyz, max_diff_ns=10_000_000)  # 2 ms stamp offset
    assert ours.rmse_m == pytest.approx(theirs, rel=1e-9)
    assert 0.01 < ours.rmse_m < 0.03


def test_tum_file_parses_back(tmp_path):
    t, xyz = _trajectory(20)
    R = Rotation.from_euler("zyx", np.c_[t, 0.1 * t, -0.2 * t]).as_matrix()
    stamps = 1403636579763555584 + np.arange(20, dtype=np.int64) * 50_000_000
    path = write_tum(tmp_path / "est.tum", stamps, se3(R, xyz))
    rows = [line.split() for line in path.read_text().splitlines() if line and not line.startswith("#")]
    back = np.array([[float(v) for v in r[1:]] for r in rows])      # tx ty tz qx qy qz qw
    np.testing.assert_allclose(back[:, :3], xyz, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(back[:, 3:]).as_matrix(), R, atol=1e-12)
    secs = [int(r[0].split(".")[0]) * 10**9 + int(r[0].split(".")[1].ljust(9, "0")) for r in rows]
    assert secs == stamps.tolist()                                  # exact, from the integer nanoseconds
    assert rows[0][0] == "1403636579.763555584"


def test_associate_nearest_within_tolerance():
    ref = np.array([0, 100, 200, 300], np.int64)
    est = np.array([-50, 49, 151, 260, 420], np.int64)
    i, j = associate(est, ref, max_diff_ns=50)
    assert i.tolist() == [0, 1, 2, 3] and j.tolist() == [0, 0, 2, 3]

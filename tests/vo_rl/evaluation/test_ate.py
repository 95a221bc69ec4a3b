"""ATE: our Umeyama alignment and RMSE against a known transform and against evo (GPL-3.0, a
test-only dependency), TUM output read back by evo, nearest-stamp association."""

from __future__ import annotations

import copy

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


def test_ate_matches_evo():
    evo_traj = pytest.importorskip("evo.core.trajectory")
    from evo.core import metrics, sync

    t, xyz = _trajectory()
    q = Rotation.from_euler("z", t[:, None]).as_quat(scalar_first=True)
    G = Rotation.from_euler("zyx", [0.7, 0.1, -0.2])
    noise = np.random.default_rng(0).normal(0, 0.01, xyz.shape)
    est_xyz = G.apply(xyz) + [1, 2, 3] + noise
    est_q = (G * Rotation.from_quat(q, scalar_first=True)).as_quat(scalar_first=True)
    ref = evo_traj.PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=q, timestamps=t)
    est = evo_traj.PoseTrajectory3D(positions_xyz=est_xyz, orientations_quat_wxyz=est_q, timestamps=t + 0.002)
    ref_a, est_a = sync.associate_trajectories(ref, est, max_diff=0.01)
    est_al = copy.deepcopy(est_a)
    est_al.align(ref_a, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_a, est_al))
    theirs = ape.get_statistic(metrics.StatisticsType.rmse)
    t_ns = np.round(t * 1e9).astype(np.int64)
    ours = ate(t_ns + 2_000_000, est_xyz, t_ns, xyz, max_diff_ns=10_000_000)
    assert ours.rmse_m == pytest.approx(theirs, rel=1e-9)
    assert 0.01 < ours.rmse_m < 0.03


def test_tum_file_reads_back_in_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    t, xyz = _trajectory(20)
    R = Rotation.from_euler("zyx", np.c_[t, 0.1 * t, -0.2 * t]).as_matrix()
    stamps = 1403636579763555584 + np.arange(20, dtype=np.int64) * 50_000_000
    path = write_tum(tmp_path / "est.tum", stamps, se3(R, xyz))
    back = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(back.positions_xyz, xyz, atol=1e-12)
    np.testing.assert_allclose(back.timestamps, stamps / 1e9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(Rotation.from_quat(back.orientations_quat_wxyz, scalar_first=True).as_matrix(),
                               R, atol=1e-12)
    first = path.read_text().splitlines()[1].split()[0]
    assert first == "1403636579.763555584"  # exact, from the integer nanoseconds


def test_associate_nearest_within_tolerance():
    ref = np.array([0, 100, 200, 300], np.int64)
    est = np.array([-50, 49, 151, 260, 420], np.int64)
    i, j = associate(est, ref, max_diff_ns=50)
    assert i.tolist() == [0, 1, 2, 3] and j.tolist() == [0, 0, 2, 3]

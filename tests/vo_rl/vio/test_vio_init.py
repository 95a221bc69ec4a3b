"""Initialisation from motion (vo_rl.vio.init_motion) and --init auto.

The solve is checked on exact synthetic data against the state it was generated from (a moving,
accelerating rig; a gyro bias to recover; constant velocity and rest, where scale is not
observable), then inside the VIO on the fixture sequences: UZH-FPV moving from its first image,
EuRoC starting at rest. Figures at the commit (load ~3-4): UZH-FPV 3 s from motion 2.5 cm ATE
(ground-truth init 0.5 cm); EuRoC 10 s from motion after the 1.5 s rest 1.7 cm (rest init 1.4 cm).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import EUROC_KEY, UZH_KEY
from scipy.spatial.transform import Rotation

from vo_data.errors import UserError
from vo_rl.frontend import load_frontend_preset
from vo_rl.vio.estimator import VioConfig
from vo_rl.vio.init_motion import NotObservable, initialise_from_motion
from vo_rl.vio.run import load_sequence, run_once

G = 9.81
F_PX = 460.0


def _synthetic_window(accel_m_s2, v0_world, bias_gyro=(0.0, 0.0, 0.0), lever=(0.0, 0.0, 0.0), seed=0):
    """An exact window: body at p(t) = v0 t + a t^2 / 2 + 0.1 sin(3t) (a, v0 in the world),
    R(t) = R0 Exp(w t); camera = body (rotation) at ``lever``; 150 landmarks 2-6 m ahead; tracks at
    10 Hz for 1 s with 0.3 px noise; IMU at 200 Hz from the analytic derivatives."""
    rng = np.random.default_rng(seed)
    bias_gyro, lever = np.asarray(bias_gyro, float), np.asarray(lever, float)
    R0 = Rotation.from_euler("ZYX", [0.3, -1.4, 0.1]).as_matrix()  # camera z roughly horizontal
    w = np.array([0.15, -0.2, 0.1])
    a = np.asarray(accel_m_s2, float)
    v0 = np.asarray(v0_world, float)
    wiggle = np.array([0.1, -0.05, 0.08]) * (np.linalg.norm(a) > 0)

    def pose(t):
        R = R0 @ Rotation.from_rotvec(w * t).as_matrix()
        return R, v0 * t + 0.5 * a * t ** 2 + wiggle * np.sin(3 * t)

    imu_t = np.arange(-0.1, 1.1, 0.005)
    gyro = np.tile(w, (len(imu_t), 1)) + bias_gyro
    accel = np.array([pose(t)[0].T @ (a - 9 * wiggle * np.sin(3 * t) - [0, 0, -G]) for t in imu_t])
    kf_t = np.arange(11) * 0.1
    X = (R0 @ np.c_[rng.uniform(-2, 2, 150), rng.uniform(-1.5, 1.5, 150), rng.uniform(2, 6, 150)].T).T + lever
    ids, uv = [], []
    for t in kf_t:
        R, p = pose(t)
        xc = (X - (p + R @ lever)) @ R
        ok = xc[:, 2] > 0.5
        ids.append(np.flatnonzero(ok))
        uv.append(xc[ok, :2] / xc[ok, 2:] + rng.normal(0, 0.3 / F_PX, (ok.sum(), 2)))
    T_bc = np.eye(4)
    T_bc[:3, 3] = lever
    truth = {"g_b0": R0.T @ np.array([0, 0, -G]), "v_b0": R0.T @ (v0 + 3 * wiggle)}  # dp/dt at 0
    return (_ns(kf_t), ids, uv, _ns(imu_t), gyro, accel, T_bc, F_PX, G), truth


def _ns(t_s):
    return np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_motion_solve_recovers_gravity_velocity_and_gyro_bias():
    bias = np.array([0.01, -0.02, 0.015])
    args, truth = _synthetic_window([0.8, -0.5, 0.4], [0.6, 0.3, -0.1], bias, lever=np.array([0.05, -0.02, 0.01]))
    m = initialise_from_motion(*args)
    assert _angle_deg(m.gravity_b0_m_s2, truth["g_b0"]) < 0.3
    v_b0 = m.R_world_b0.T @ m.v_world_m_s
    assert np.linalg.norm(v_b0 - truth["v_b0"]) < 0.03 * np.linalg.norm(truth["v_b0"])  # measured 1.6 %
    np.testing.assert_allclose(m.bias_gyro_rad_s, bias, atol=2e-3)
    assert m.scale_rel_std < 0.02 and m.rms_px < 1.0
    # the world attitude puts gravity on -z (yaw free)
    np.testing.assert_allclose(m.R_world_b0 @ m.gravity_b0_m_s2, [0, 0, -G], atol=1e-9)


@pytest.mark.parametrize("accel, v0, why", [([0, 0, 0], [0.8, 0.2, 0.0], "scale is not observed"),
                                            ([0, 0, 0], [0, 0, 0], "parallax")])
def test_motion_solve_refuses_constant_velocity_and_rest(accel, v0, why):
    args, _ = _synthetic_window(accel, v0)
    with pytest.raises(NotObservable, match=why):
        initialise_from_motion(*args)


def _preset(name):
    return load_frontend_preset(f"configs/frontend/{name}.yaml")[1]


def test_motion_init_on_a_sequence_moving_from_its_first_image(uzh):
    seq = load_sequence(uzh, UZH_KEY)
    r = run_once(seq, _preset("uzhfpv_indoor"), VioConfig(init="motion"))
    assert r.vio.init == "motion" and "from motion" in r.vio.notes[0]
    assert r.vio.motion_init.scale_rel_std <= 0.05
    assert r.ate.rmse_m < 0.04, r.ate.rmse_m
    auto = run_once(seq, _preset("uzhfpv_indoor"), VioConfig(init="auto"))
    assert auto.vio.init == "motion" and "auto chose motion" in auto.vio.notes[0]
    assert auto.ate.rmse_m == pytest.approx(r.ate.rmse_m, abs=1e-9)


def test_motion_init_waits_for_motion_and_auto_takes_rest_at_rest(euroc):
    seq = load_sequence(euroc, EUROC_KEY)
    r = run_once(seq, _preset("euroc"), VioConfig(init="motion"))
    first = (r.vio.stamp_ns[0] - seq.stamp_ns[0]) * 1e-9
    assert 1.3 < first < 2.5  # the rig rests for 1.5 s: the solve refuses until it moves
    assert r.ate.rmse_m < 0.03, r.ate.rmse_m
    auto = run_once(seq, _preset("euroc"), VioConfig(init="auto"), frames=60)
    assert auto.vio.init == "rest" and "auto chose rest" in auto.vio.notes[0]


def test_motion_init_refuses_too_little_motion_in_one_line(euroc, tmp_path, monkeypatch, capsys):
    import sys

    from vo_rl.cli import main

    monkeypatch.setattr(sys, "argv", ["vo-rl", "vio", euroc, "--trajectory", EUROC_KEY, "--init", "motion",
                                      "--frames", "25", "--out", str(tmp_path / "o"), "--quiet"])
    with pytest.raises(SystemExit) as e:
        main()
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert e.value.code == 2 and len(err) == 1, err
    assert "--init motion: not initialised" in err[0] and "too small to observe scale" in err[0]
    with pytest.raises(UserError, match="too small to observe scale"):
        run_once(load_sequence(euroc, EUROC_KEY), _preset("euroc"), VioConfig(init="motion"), frames=25)

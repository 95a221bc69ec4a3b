"""The step reward r = r_track + r_cov + r_comp on hand-computed cases."""

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from vo_data.config import load_yaml_config
from vo_data.errors import UserError
from vo_rl.scoring import reward as RW
from vo_rl.scoring.runtime_model import RuntimeModelConfig

ROOT = Path(__file__).resolve().parents[3]
ZERO_COST = RuntimeModelConfig(tau_c_us=0, nu1=0, nu2=0, nu3=0, nu4=0, nu5=0, nu6=0)


def _update(pts, prev, n_klt=0, n_ransac=0, N_ransac=0):
    return SimpleNamespace(pts=np.asarray(pts, float).reshape(-1, 2),
                           prev_pts=np.asarray(prev, float).reshape(-1, 2),
                           n_klt=n_klt, n_ransac=n_ransac, N_ransac=N_ransac)


def _const_flow(h=64, w=64, dx=2.0, dy=-1.0):
    flow = np.zeros((h, w, 2), np.float32)
    flow[..., 0], flow[..., 1] = dx, dy
    return flow, np.zeros((h, w), np.uint8)


def test_no_tracks_within_budget():
    flow, mask = _const_flow()
    r = RW.step_reward([_update([], [])], [flow], [mask], 15, RW.RewardConfig(), ZERO_COST)
    assert (r.Q, r.N_eff, r.S, r.F, r.n_valid) == (0.0, 0.0, 1.0, 1.0, 0)
    assert (r.r_track, r.r_cov, r.r_comp, r.D_s, r.over_budget) == (-8.0, 0.0, 0.0, 0.0, False)
    assert r.reward == -8.0


def test_perfect_spread_tracks_score_two():
    flow, mask = _const_flow()
    # 64 tracks, one per 8x8 cell, exactly following the flow
    ys, xs = np.mgrid[0:8, 0:8]
    prev = np.c_[xs.ravel() * 8 + 2.0, ys.ravel() * 8 + 3.0]
    pts = prev + [2.0, -1.0]
    r = RW.step_reward([_update(pts, prev)], [flow], [mask], 15, RW.RewardConfig(), ZERO_COST)
    assert (r.Q, r.N_eff, r.S, r.F) == (1.0, 64.0, 0.0, 0.0)
    assert r.coverage == pytest.approx(1.0)
    assert r.reward == pytest.approx(1.0 + 1.0)


def test_tracks_without_prev_are_not_correspondences():
    flow, mask = _const_flow()
    prev = np.array([[10.0, 10.0], [np.nan, np.nan]])
    pts = np.array([[12.0 + 3.0, 9.0 + 4.0], [30.0, 30.0]])  # e = 5 for the first
    r = RW.step_reward([_update(pts, prev)], [flow], [mask], 15, RW.RewardConfig(), ZERO_COST)
    q = math.exp(-5 / 3)
    assert r.n_valid == 1 and r.Q == pytest.approx(q) and r.coverage == 0.0  # e = 5 is not < 5


def test_runtime_summed_over_updates_and_terms_averaged():
    flow, mask = _const_flow()
    prev = np.c_[np.arange(40) % 8 * 8 + 1.0, np.arange(40) // 8 * 8 + 1.0]
    good = _update(prev + [2.0, -1.0], prev, n_klt=1000, n_ransac=50, N_ransac=100)
    empty = _update([], [], n_klt=0, n_ransac=0, N_ransac=0)
    cfg = RuntimeModelConfig()
    r = RW.step_reward([good, empty], [flow, flow], [mask, mask], 15, RW.RewardConfig(s=3), cfg)
    tau_ms = (647.4551 + 187.9201 + 0.0166 * 225) * 1e-3   # Table II by hand
    assert r.tau_hat_ms == pytest.approx(tau_ms)
    d = max(0.0, (3 * 10 * tau_ms - 100) / 100)
    assert r.D_s == pytest.approx(d) and r.over_budget == (d > 0)
    assert r.r_track == pytest.approx((1.0 + (-8.0)) / 2)
    assert r.r_cov == pytest.approx((min(40 / 64 / 0.3, 1) + 0) / 2)
    assert r.n_updates == 2


@pytest.mark.parametrize("tau_ms, s, d, r_comp", [(5.0, 1, 0.0, 0.0), (5.0, 3, 0.5, -0.125),
                                                  (12.0, 1, 0.2, -0.02), (12.0, 3, 2.6, -2.0),
                                                  (1000.0, 1, 99.0, -2.0)])
def test_budget_terms(tau_ms, s, d, r_comp):
    got = RW.budget_terms(tau_ms, RW.RewardConfig(s=s), RuntimeModelConfig())
    assert got[0] == pytest.approx(d) and got[1] == pytest.approx(r_comp)
    assert got[2] == (d > 0)


def test_config_yaml_and_validation():
    cfg = load_yaml_config(RW.RewardConfig, ROOT / "configs" / "reward.yaml", "reward")
    assert cfg == RW.RewardConfig(s=1.0, budget_ms=100.0)
    with pytest.raises(UserError, match="s"):
        RW.RewardConfig(s=0)
    with pytest.raises(UserError, match="budget_ms"):
        RW.RewardConfig(budget_ms=-1)

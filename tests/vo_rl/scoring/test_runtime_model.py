"""Runtime model (Table II), budget overrun, r_comp and the least-squares calibration fit."""

from pathlib import Path

import numpy as np
import pytest

from vo_data.config import load_yaml_config
from vo_data.errors import UserError
from vo_rl.scoring import runtime_model as R

ROOT = Path(__file__).resolve().parents[3]


def test_paper_coefficients_by_hand():
    cfg = R.RuntimeModelConfig()
    # n_klt = 1000, w = 15, n_ransac = 50, N_ransac = 100, Table II by hand:
    exp = (187.9201 + 0.0731 * 1000 + 0.0166 * 225 + 0.0010 * 1000 * 225
           + 2.4456 * 50 + 0.1042 * 100 + 0.0050 * 50 * 100)
    assert exp == pytest.approx(647.4551)
    assert R.update_runtime_us(cfg, 1000, 15, 50, 100)[0] == pytest.approx(exp)
    # a step of K = 2 updates sums them (tau_c twice)
    two = R.step_runtime_ms(cfg, [1000, 0], 15, [50, 0], [100, 0])
    assert two == pytest.approx((exp + 187.9201 + 0.0166 * 225) * 1e-3)


def test_yaml_matches_defaults():
    cfg = load_yaml_config(R.RuntimeModelConfig, ROOT / "configs" / "runtime_model.yaml",
                           "runtime_model")
    assert cfg == R.RuntimeModelConfig()
    assert (cfg.tau_c_us, cfg.nu4, cfg.beta0) == (187.9201, 2.4456, 10.0)


def test_config_rejects_negative_and_nonfinite():
    with pytest.raises(UserError, match="nu3"):
        R.RuntimeModelConfig(nu3=-0.1)
    with pytest.raises(UserError, match="tau_c_us"):
        R.RuntimeModelConfig(tau_c_us=float("inf"))
    with pytest.raises(UserError, match="beta0"):
        R.RuntimeModelConfig(beta0=0.0)


@pytest.mark.parametrize("tau_ms, s, d", [(5.0, 1, 0.0), (5.0, 3, 0.5), (10.0, 1, 0.0),
                                          (12.0, 1, 0.2), (12.0, 3, 2.6), (3.0, 3, 0.0)])
def test_overrun(tau_ms, s, d):
    assert R.overrun(tau_ms, s, 10.0, 100.0) == pytest.approx(d)


def test_comp_reward_bounds():
    assert R.comp_reward(0.0) == 0.0
    assert R.comp_reward(0.2) == pytest.approx(-0.02)
    assert R.comp_reward(2.0) == pytest.approx(-2.0)
    assert R.comp_reward(2.6) == -2.0
    assert R.comp_reward(1e9) == -2.0


def _synthetic(rng, n):
    n_klt = rng.integers(0, 12000, n)
    w = rng.choice(np.arange(3, 42, 2), n)
    n_ransac = rng.integers(0, 300, n)
    N_ransac = rng.integers(0, 220, n)
    return R.design_matrix(n_klt, w, n_ransac, N_ransac)


def test_fit_recovers_known_coefficients():
    rng = np.random.default_rng(7)
    X = _synthetic(rng, 3000)
    true = R.RuntimeModelConfig().coefficients
    y = X @ true
    # nu2 w^2 is at most 28 us against a spread of ~1.7 ms: small noise keeps it identifiable
    sigma = 0.005 * y.std()
    y_noisy = y + rng.normal(0, sigma, y.size)
    fit = R.fit_runtime_model(X, y_noisy)
    np.testing.assert_allclose(fit.coefficients, true, rtol=0.1)
    assert fit.r2 > 0.999
    assert fit.rmse_us == pytest.approx(sigma, rel=0.1)
    np.testing.assert_allclose(sum(fit.term_mean_us), y_noisy.mean(), rtol=1e-3)
    # unconstrained least squares agrees on well-posed data
    ls = R.fit_runtime_model(X, y_noisy, nonneg=False)
    np.testing.assert_allclose(ls.coefficients, true, rtol=0.1)
    cfg = fit.config(beta0=4.0, platform="test")
    assert cfg.beta0 == 4.0 and cfg.coefficients == pytest.approx(fit.coefficients)


def test_nonneg_fit_keeps_costs_non_negative():
    rng = np.random.default_rng(3)
    X = _synthetic(rng, 500)
    true = np.array([100.0, 0.05, 0.0, 0.001, 2.0, 0.0, 0.004])
    y = X @ true + rng.normal(0, 30.0, 500)
    fit = R.fit_runtime_model(X, y)
    assert min(fit.coefficients) >= 0.0
    np.testing.assert_allclose(np.array(fit.coefficients)[[1, 3, 4, 6]], true[[1, 3, 4, 6]],
                               rtol=0.25)


def test_fit_subset_of_columns():
    rng = np.random.default_rng(5)
    X = _synthetic(rng, 800)
    true = np.array([0.0, 0.07, 0.02, 0.001, 0.0, 0.0, 0.0])
    fit = R.fit_runtime_model(X, X @ true, columns=R.KLT_TERMS)
    np.testing.assert_allclose(fit.coefficients, true, rtol=1e-6, atol=1e-9)
    assert fit.r2 == pytest.approx(1.0)


def test_trimmed_fit_ignores_preemption_spikes():
    rng = np.random.default_rng(11)
    X = _synthetic(rng, 1000)
    true = R.RuntimeModelConfig().coefficients
    y = X @ true + rng.normal(0, 5.0, 1000)
    spikes = rng.random(1000) < 0.05
    y[spikes] += rng.uniform(2000, 10000, spikes.sum())   # the scheduler took the core away
    plain = R.fit_runtime_model(X, y)
    fit, keep = R.fit_trimmed(X, y)
    assert np.array_equal(~keep, spikes) or (~keep)[spikes].mean() > 0.95
    assert keep[~spikes].mean() > 0.98
    err_plain = np.abs(np.array(plain.coefficients) - true) / true
    err_trim = np.abs(np.array(fit.coefficients) - true) / true
    assert err_trim.max() < 0.1 < err_plain.max()


def test_calibrate_runtime_cli_saves_a_loadable_config(fixture_store, tmp_path):
    from typer.testing import CliRunner

    from vo_rl.cli import app

    out = tmp_path / "rt.local.yaml"
    res = CliRunner().invoke(app, ["calibrate-runtime", fixture_store, "--frames", "6",
                                   "--settings", "4", "--seed", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "R^2" in res.output and "nu6" in res.output
    cfg = load_yaml_config(R.RuntimeModelConfig, out, "runtime_model")
    assert min(cfg.coefficients) >= 0 and cfg.beta0 == 10.0
    import yaml

    cal = yaml.safe_load(out.read_text())["calibration"]
    assert cal["n_samples"] + cal["n_dropped_outliers"] == 6 * 4
    assert cal["clock"] == "cpu" and -1.0 <= cal["r2"] <= 1.0


def test_calibration_settings_are_seeded(fixture_store):
    from vo_rl.evaluation.calibrate import CalibrationConfig, collect_samples
    from vo_rl.frontend.config import FrontendConfig

    cfg = CalibrationConfig(frames=4, settings=3, seed=5, warmup_frames=2)
    a = collect_samples(fixture_store, FrontendConfig(), cfg, progress=False)
    b = collect_samples(fixture_store, FrontendConfig(), cfg, progress=False)
    # same seed: same settings and frames, so the same counters (times differ, counts do not)
    for k in ("n_klt", "patch_size_px", "n_ransac", "N_ransac"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.n_klt.size == 12 and len(set(a.patch_size_px)) > 1

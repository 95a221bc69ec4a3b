"""Gamma-domain noise: residual statistics in linear intensity, clipping, seeding."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from vo_data.errors import UserError
from vo_data.noise import apply_gamma_noise, frame_rng, gamma_noise, sample_eps, stable_hash

SIGMA, GAMMA = 0.0125, 2.2


def test_float_core_residual_on_mid_grey_is_gaussian_sigma():
    n = 512 * 512
    image = np.full((512, 512), 0.5, np.float32)
    out = apply_gamma_noise(image, sample_eps(image.shape, SIGMA, np.random.default_rng(0)), GAMMA)
    residual = out.astype(np.float64) ** GAMMA - 0.5 ** GAMMA
    assert residual.std() == pytest.approx(SIGMA, rel=0.05)
    assert abs(residual.mean()) < 4 * SIGMA / np.sqrt(n)


def test_uint8_residual_on_mid_grey_accounts_for_quantisation():
    n = 512 * 512
    grey = np.full((512, 512), 128, np.uint8)
    out = gamma_noise(grey, SIGMA, GAMMA, np.random.default_rng(1))
    lin = lambda u: (u.astype(np.float64) / 255.0) ** GAMMA  # noqa: E731
    residual = lin(out) - lin(np.uint8(128))
    # Rounding to 8 bits adds about (code step in linear)^2 / 12 of variance.
    step = lin(np.uint8(129)) - lin(np.uint8(128))
    expected_std = np.sqrt(SIGMA ** 2 + step ** 2 / 12)
    assert residual.std() == pytest.approx(expected_std, rel=0.05)
    assert residual.std() == pytest.approx(SIGMA, rel=0.05)
    assert abs(residual.mean()) < 4 * SIGMA / np.sqrt(n) + step / 8


def test_clipping_keeps_range_and_biases_black_up():
    black = np.zeros((256, 256), np.float32)
    eps = sample_eps(black.shape, SIGMA, np.random.default_rng(2))
    out = apply_gamma_noise(black, eps, GAMMA)
    assert out.min() >= 0.0 and out.max() <= 1.0
    # E[clip(eps, 0, 1)] = sigma / sqrt(2 pi) for eps ~ N(0, sigma^2).
    assert (out.astype(np.float64) ** GAMMA).mean() == pytest.approx(SIGMA / np.sqrt(2 * np.pi), rel=0.05)
    white = np.ones((64, 64), np.float32)
    assert apply_gamma_noise(white, eps[:64, :64], GAMMA).max() <= 1.0


def test_zero_sigma_is_identity():
    img = np.random.default_rng(3).integers(0, 256, (40, 50), dtype=np.uint8)
    assert np.array_equal(gamma_noise(img, 0.0, GAMMA, None), img)
    eps = np.zeros(img.shape, np.float32)
    out = apply_gamma_noise(img.astype(np.float32) / 255, eps, GAMMA)
    assert np.array_equal(np.rint(out * 255).astype(np.uint8), img)


def test_frame_noise_depends_only_on_seed_trajectory_and_frame():
    img = np.full((32, 32), 100, np.uint8)
    a = gamma_noise(img, SIGMA, GAMMA, frame_rng(7, "env/Data_easy/P000", 5))
    b = gamma_noise(img, SIGMA, GAMMA, frame_rng(7, "env/Data_easy/P000", 5))
    assert np.array_equal(a, b)
    for other in [frame_rng(8, "env/Data_easy/P000", 5), frame_rng(7, "env/Data_easy/P001", 5),
                  frame_rng(7, "env/Data_easy/P000", 6)]:
        assert not np.array_equal(a, gamma_noise(img, SIGMA, GAMMA, other))


def test_stable_hash_is_the_same_in_every_process():
    code = "from vo_data.noise import stable_hash; print(stable_hash('env/Data_hard/P003'))"
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={"PYTHONHASHSEED": str(s)}).stdout.strip() for s in (1, 2)}
    assert outs == {str(stable_hash("env/Data_hard/P003"))}


def test_bad_parameters_raise_user_errors():
    img = np.zeros((4, 4), np.uint8)
    with pytest.raises(UserError, match="sigma"):
        gamma_noise(img, -0.1, GAMMA, np.random.default_rng(0))
    with pytest.raises(UserError, match="gamma"):
        gamma_noise(img, SIGMA, 0.0, np.random.default_rng(0))
    with pytest.raises(UserError, match="rng"):
        gamma_noise(img, SIGMA, GAMMA, None)

"""Gamma-domain noise: residual statistics in linear intensity, clipping, seeding."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from vo_data.errors import UserError
from vo_data.noise import (apply_gamma_noise, frame_rng, gamma_noise, normal_table, sample_eps, stable_hash,
                           standard_normals)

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


def test_standard_normals_are_normal_and_seeded():
    from scipy import stats

    z32 = standard_normals((700, 900), np.random.default_rng(5))
    assert z32.dtype == np.float32 and z32.shape == (700, 900)
    z = z32.astype(np.float64)
    n = z.size
    assert abs(z.mean()) < 4 / np.sqrt(n)
    assert z.std() == pytest.approx(1.0, rel=4 * np.sqrt(2 / n))
    # against the normal CDF: Kolmogorov-Smirnov distance at the level of the sample size
    assert stats.kstest(z.reshape(-1), "norm").statistic < 2.0 / np.sqrt(n)
    assert np.abs(z).max() <= 4.4 and (np.abs(z) > 3).mean() == pytest.approx(2 * stats.norm.sf(3), rel=0.1)
    table = normal_table().astype(np.float64)
    assert table.size == 65536 and np.all(np.diff(table) > 0)
    assert np.array_equal(standard_normals((7, 9), np.random.default_rng(5)),
                          standard_normals((7, 9), np.random.default_rng(5)))
    assert not np.array_equal(standard_normals((7, 9), np.random.default_rng(5)),
                              standard_normals((7, 9), np.random.default_rng(6)))


def test_compiled_noise_is_the_model_on_the_same_normals():
    # gamma_noise's compiled pass against the model computed in float64 from standard_normals of
    # the same generator state: decode, add sigma z, clip, round 255 * L**(1/gamma) to nearest.
    img = np.random.default_rng(8).integers(0, 256, (123, 77), dtype=np.uint8)  # size not a multiple of 4
    sigma = 0.05
    out = gamma_noise(img, sigma, GAMMA, frame_rng(3, "k", 2))
    z = standard_normals(img.shape, frame_rng(3, "k", 2)).astype(np.float64)
    lin = np.clip((img / 255.0) ** GAMMA + sigma * z, 0.0, 1.0)
    expected = np.rint(255.0 * lin ** (1 / GAMMA))
    diff = np.abs(out.astype(np.float64) - expected)
    assert diff.max() <= 1 and (diff == 0).mean() > 0.999

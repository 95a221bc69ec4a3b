"""Gamma-domain sensor noise: additive Gaussian noise on linear intensity, and its seeding.

numpy and one compiled pass (:mod:`vo_data.blur_kernels`), no I/O. The model (seed paper, "Sensor Noise"): for a noise-free image ``I`` in [0, 1],
``I_noisy = clip(I**gamma + eps, 0, 1)**(1/gamma)`` with ``eps ~ N(0, sigma**2)``, gamma 2.2 and
sigma 0.0125 by default. Sample, then apply: :func:`sample_eps` draws ``eps`` from an explicit
generator, :func:`apply_gamma_noise` is deterministic given it. :func:`frame_rng` makes the noise
of a frame depend only on (seed, trajectory key, frame index), so any worker order gives the same
bytes.
"""

from __future__ import annotations

import hashlib

import numpy as np

from vo_data import blur_kernels
from vo_data.blur import encode_tables, linear_lut
from vo_data.errors import expect

DEFAULT_SIGMA = 0.0125
DEFAULT_GAMMA = 2.2


def stable_hash(text: str) -> int:
    """A 64-bit integer hash of ``text`` that is the same in every process (unlike ``hash()``)."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def frame_rng(seed: int, traj_key: str, frame_index: int) -> np.random.Generator:
    """The generator for one frame's noise: a function of (seed, trajectory key, frame index) only."""
    expect(seed >= 0 and frame_index >= 0,
           f"seed = {seed!r}, frame_index = {frame_index!r}; expected integers >= 0")
    return np.random.default_rng(np.random.SeedSequence([int(seed), stable_hash(traj_key),
                                                         int(frame_index)]))


def sample_eps(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Draw linear-intensity noise ``eps ~ N(0, sigma**2)``, ``shape`` float32."""
    expect(sigma >= 0, f"sigma = {sigma!r}; expected a value >= 0")
    return rng.standard_normal(shape, dtype=np.float32) * np.float32(sigma)


def apply_gamma_noise(image01: np.ndarray, eps: np.ndarray, gamma: float = DEFAULT_GAMMA) -> np.ndarray:
    """``clip(image01**gamma + eps, 0, 1)**(1/gamma)``: float32, same shape as ``image01`` in [0, 1]."""
    expect(gamma > 0, f"gamma = {gamma!r}; expected a value > 0")
    expect(eps.shape == image01.shape, f"eps: shape {eps.shape}; expected {image01.shape}")
    linear = np.power(np.asarray(image01, np.float32), np.float32(gamma)) + eps
    np.clip(linear, 0.0, 1.0, out=linear)
    return np.power(linear, np.float32(1.0 / gamma))


def gamma_noise(image_u8: np.ndarray, sigma: float = DEFAULT_SIGMA, gamma: float = DEFAULT_GAMMA,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """Add gamma-domain Gaussian noise to an 8-bit gamma-encoded image.

    Args:
        image_u8: (H,W) or (H,W,C) uint8.
        sigma: std of the noise in linear intensity, [0, 1] scale (>= 0).
        gamma: encoding gamma (> 0).
        rng: the generator (e.g. :func:`frame_rng`); required when ``sigma > 0``.

    Returns:
        Same shape, uint8: the nearest 8-bit code of ``clip(decode(I) + sigma z, 0, 1)``, with ``z``
        the generator's ``standard_normal`` draw of the image's shape (float32), so the model of
        :func:`apply_gamma_noise` with ``eps = sigma z``. Exactly ``image_u8`` when ``sigma == 0``.
    """
    expect(image_u8.dtype == np.uint8, f"image: dtype {image_u8.dtype}; expected uint8")
    expect(sigma >= 0, f"sigma = {sigma!r}; expected a value >= 0")
    expect(gamma > 0, f"gamma = {gamma!r}; expected a value > 0")
    if sigma == 0:
        return image_u8.copy()
    expect(rng is not None, "gamma_noise: sigma > 0 needs an rng (numpy.random.Generator)")
    z = rng.standard_normal(image_u8.shape, dtype=np.float32)
    image = np.ascontiguousarray(image_u8)
    out = np.empty_like(image)
    thresholds, table = encode_tables(float(gamma))
    # one compiled pass: decode (table), add sigma * z, clip, exact 8-bit encode
    blur_kernels.gamma_noise(image.reshape(image.shape[0], -1), z.reshape(image.shape[0], -1), float(sigma),
                             linear_lut(float(gamma)), thresholds, table, out.reshape(image.shape[0], -1))
    return out

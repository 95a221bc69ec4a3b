"""The paper's frontend runtime model (Table II) and computational-budget reward (pure numpy).

Per frontend update j::

    tau_j = tau_c + nu1 n_klt + nu2 w^2 + nu3 n_klt w^2          (KLT)
                  + nu4 n_ransac + nu5 N_ransac + nu6 n_ransac N_ransac   (RANSAC)

with ``n_klt`` the KLT iterations summed over features and pyramid levels, ``w`` the KLT patch
size in px, ``n_ransac`` the RANSAC iterations executed and ``N_ransac`` the correspondences
given to RANSAC. A decision step of K updates costs ``tau_hat = sum_j tau_j``. On the target
hardware it is ``beta0`` times slower; with constraint multiplier ``s`` and budget ``B``::

    D_s = max(0, (s beta0 tau_hat - B) / B),   r_comp = -0.5 min(D_s^2, 4),   over_budget = D_s > 0.

Defaults are the paper's: coefficients measured on an AMD Ryzen 9 9950X3D, ``beta0 = 10`` to a
Jetson TX2 (Cortex-A57), ``B = 100 ms``. ``vo-rl calibrate-runtime`` fits the same model on
another machine with :func:`fit_runtime_model`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from vo_data.config import check_range

#: Names of the model's terms, in the order of :func:`design_matrix` columns and coefficients.
TERM_NAMES = ("tau_c", "nu1 n_klt", "nu2 w^2", "nu3 n_klt w^2",
              "nu4 n_ransac", "nu5 N_ransac", "nu6 n_ransac N_ransac")
COEF_NAMES = ("tau_c_us", "nu1", "nu2", "nu3", "nu4", "nu5", "nu6")
#: Units of the coefficients (us = microseconds).
COEF_UNITS = ("us", "us/iter", "us/px^2", "us/(iter px^2)", "us/iter", "us/corr", "us/(iter corr)")
#: Columns of the KLT and RANSAC sections (indices into the coefficients).
KLT_TERMS = (1, 2, 3)
RANSAC_TERMS = (4, 5, 6)


@dataclass(frozen=True)
class RuntimeModelConfig:
    """Runtime-model coefficients (Table II units) and the slowdown to the target hardware.

    Attributes:
        tau_c_us: constant overhead per update, us.
        nu1..nu6: term coefficients, units in :data:`COEF_UNITS`.
        beta0: slowdown from the platform the coefficients were measured on to the target.
        platform: where the coefficients come from (free text, for the record).
    """

    tau_c_us: float = 187.9201
    nu1: float = 0.0731
    nu2: float = 0.0166
    nu3: float = 0.0010
    nu4: float = 2.4456
    nu5: float = 0.1042
    nu6: float = 0.0050
    beta0: float = 10.0
    platform: str = "AMD Ryzen 9 9950X3D (seed paper, Table II)"

    def __post_init__(self) -> None:
        for name in COEF_NAMES:
            check_range(name, getattr(self, name), 0.0, 1e12)  # finite, non-negative costs
        check_range("beta0", self.beta0, 0.0, 1e6, lo_open=True)

    @property
    def coefficients(self) -> np.ndarray:
        """(7,) float64 in :data:`COEF_NAMES` order, us per unit."""
        return np.array([getattr(self, n) for n in COEF_NAMES], dtype=np.float64)

    @classmethod
    def from_coefficients(cls, coef: np.ndarray, **kwargs) -> "RuntimeModelConfig":
        """A config with the (7,) coefficients ``coef`` and other fields from ``kwargs``."""
        c = np.asarray(coef, dtype=np.float64).reshape(7)
        return cls(**{n: float(v) for n, v in zip(COEF_NAMES, c)}, **kwargs)


def _one_value(v) -> float | None:
    """``v`` as a float when it is a Python number or a one-element list of one, else None."""
    if type(v) is list and len(v) == 1:
        v = v[0]
    if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
        return float(v)
    return None


def design_matrix(n_klt: np.ndarray, patch_size_px: np.ndarray, n_ransac: np.ndarray,
                  N_ransac: np.ndarray) -> np.ndarray:
    """(N, 7) float64 regressors [1, n_klt, w^2, n_klt w^2, n_ransac, N_ransac, n_ransac N_ransac]."""
    one = _one_value(n_klt), _one_value(patch_size_px), _one_value(n_ransac), _one_value(N_ransac)
    if None not in one:
        # one update (every env step): the same float64 products, without numpy's broadcasting
        nk, w, nr, Nr = one
        w2 = w * w
        return np.array([[1.0, nk, w2, nk * w2, nr, Nr, nr * Nr]])
    nk, w, nr, Nr = (np.asarray(v, dtype=np.float64).reshape(-1)
                     for v in np.broadcast_arrays(n_klt, patch_size_px, n_ransac, N_ransac))
    w2 = w * w
    return np.stack([np.ones_like(nk), nk, w2, nk * w2, nr, Nr, nr * Nr], axis=1)


def update_runtime_us(cfg: RuntimeModelConfig, n_klt, patch_size_px, n_ransac,
                      N_ransac) -> np.ndarray:
    """Modelled runtime of each update, (N,) float64 in us on the coefficients' platform."""
    return design_matrix(n_klt, patch_size_px, n_ransac, N_ransac) @ cfg.coefficients


def step_runtime_ms(cfg: RuntimeModelConfig, n_klt, patch_size_px, n_ransac, N_ransac) -> float:
    """tau_hat of one decision step: the modelled runtimes of its K updates summed, in ms."""
    return float(update_runtime_us(cfg, n_klt, patch_size_px, n_ransac, N_ransac).sum()) * 1e-3


def overrun(tau_hat_ms: float, s: float, beta0: float, budget_ms: float) -> float:
    """D_s = max(0, (s beta0 tau_hat - B) / B), dimensionless."""
    return max(0.0, (s * beta0 * tau_hat_ms - budget_ms) / budget_ms)


def comp_reward(d_s: float) -> float:
    """r_comp = -0.5 min(D_s^2, 4), in [-2, 0]."""
    return -0.5 * min(d_s * d_s, 4.0) if d_s > 0 else 0.0


@dataclass(frozen=True)
class RuntimeFit:
    """Result of :func:`fit_runtime_model`; times in us."""

    coefficients: tuple[float, ...]   # (7,) in COEF_NAMES order
    r2: float
    rmse_us: float
    mean_measured_us: float
    n_samples: int
    term_mean_us: tuple[float, ...]   # mean contribution of each term over the samples

    def config(self, **kwargs) -> RuntimeModelConfig:
        """The fitted coefficients as a config (``kwargs``: beta0, platform)."""
        return RuntimeModelConfig.from_coefficients(np.array(self.coefficients), **kwargs)

    def coefficient_rows(self) -> list[tuple[str, float, str, float]]:
        """(name, value, unit, mean contribution us) per coefficient."""
        return list(zip(COEF_NAMES, self.coefficients, COEF_UNITS, self.term_mean_us))


def r_squared(measured: np.ndarray, predicted: np.ndarray) -> float:
    """Coefficient of determination 1 - SS_res / SS_tot (NaN when measured is constant)."""
    y = np.asarray(measured, dtype=np.float64)
    p = np.asarray(predicted, dtype=np.float64)
    ss_tot = float(((y - y.mean()) ** 2).sum())
    return float("nan") if ss_tot == 0 else 1.0 - float(((y - p) ** 2).sum()) / ss_tot


def fit_runtime_model(X: np.ndarray, measured_us: np.ndarray, *, nonneg: bool = True,
                      columns: tuple[int, ...] = tuple(range(7))) -> RuntimeFit:
    """Least-squares fit of the model's coefficients to measured update times.

    Args:
        X: (N, 7) regressors from :func:`design_matrix`.
        measured_us: (N,) measured update times, us.
        nonneg: non-negative least squares (``scipy.optimize.nnls``; every term is a cost, so a
            negative coefficient would only fit noise) instead of plain ``numpy.linalg.lstsq``.
        columns: terms to fit; the others are fixed at 0 (e.g. a KLT-section fit uses (1, 2, 3)).

    Returns:
        The coefficients, R^2 and RMSE on the samples, and each term's mean contribution.
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(measured_us, dtype=np.float64).reshape(-1)
    if X.ndim != 2 or X.shape[1] != 7 or X.shape[0] != y.size:
        raise ValueError(f"X {X.shape} must be (N, 7) with N = {y.size}")
    cols = list(columns)
    A = X[:, cols]
    # Columns span many orders of magnitude (1 vs n_klt w^2 ~ 1e7): scale to unit norm first.
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    As = A / scale
    if nonneg:
        sol, _ = nnls(As, y)
    else:
        sol = np.linalg.lstsq(As, y, rcond=None)[0]
    coef = np.zeros(7)
    coef[cols] = sol / scale
    pred = X @ coef
    return RuntimeFit(coefficients=tuple(float(c) for c in coef), r2=r_squared(y, pred),
                      rmse_us=float(np.sqrt(np.mean((y - pred) ** 2))),
                      mean_measured_us=float(y.mean()), n_samples=int(y.size),
                      term_mean_us=tuple(float(v) for v in (X * coef).mean(axis=0)))


def fit_trimmed(X: np.ndarray, measured_us: np.ndarray, *, k: float = 4.0, rounds: int = 3,
                columns: tuple[int, ...] = tuple(range(7))) -> tuple[RuntimeFit, np.ndarray]:
    """Non-negative fit that drops timing outliers (pre-emption spikes) and refits.

    After each fit, samples whose residual lies more than ``k`` robust standard deviations
    (1.4826 x the median absolute deviation of the residuals) ABOVE the median residual are left
    out of the next fit. One-sided on purpose: being pre-empted or losing the cache only ever
    adds wall time, so the heavy upper tail of timings on a shared machine is not the frontend's
    work, while a sample faster than the model is evidence against the model and stays.

    Returns:
        (fit on the kept samples, keep (N,) bool).
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(measured_us, dtype=np.float64).reshape(-1)
    keep = np.ones(y.size, dtype=bool)
    fit = fit_runtime_model(X, y, columns=columns)
    for _ in range(rounds):
        res = y - X @ np.array(fit.coefficients)
        sigma = 1.4826 * float(np.median(np.abs(res[keep] - np.median(res[keep]))))
        new = (res - np.median(res[keep])) <= k * sigma if sigma > 0 else keep
        if new.sum() < 8 or np.array_equal(new, keep):
            break
        keep = new
        fit = fit_runtime_model(X[keep], y[keep], columns=columns)
    return fit, keep

"""The seed paper's reward for one decision step: r = r_track + r_cov + r_comp (pure numpy).

A decision step applies one action for K frontend updates (K = 1 in training). The runtime term
uses tau_hat summed over the K updates, exactly as the paper. The tracking and coverage terms
are defined per update against that update's ground-truth flow; for K > 1 they are averaged over
the K updates (for K = 1 this is the paper's definition; the paper states no K > 1 rule).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from vo_data.config import check_range
from vo_rl.scoring import metrics, runtime_model
from vo_rl.scoring.runtime_model import RuntimeModelConfig


@dataclass(frozen=True)
class RewardConfig:
    """Budget side of the reward.

    Attributes:
        s: constraint multiplier (the paper trains with 1 and 3).
        budget_ms: B_target, the frame budget on the target hardware, ms.
    """

    s: float = 1.0
    budget_ms: float = 100.0

    def __post_init__(self) -> None:
        check_range("s", self.s, 0.0, 1000.0, lo_open=True)
        check_range("budget_ms", self.budget_ms, 0.0, 1e6, lo_open=True)


@dataclass(frozen=True)
class UpdateMetrics:
    """Metrics of one frontend update against ground truth."""

    epe_px: np.ndarray               # (N,) float64 per correspondence, NaN without valid GT
    terms: metrics.TrackingTerms
    coverage: float                  # C in [0, 1]
    r_cov: float

    @property
    def valid_epe_px(self) -> np.ndarray:
        """(|M|,) EPEs of the valid correspondences."""
        return self.epe_px[np.isfinite(self.epe_px)]


def update_metrics(pts_xy: np.ndarray, prev_pts_xy: np.ndarray, flow_px: np.ndarray,
                   flow_mask: np.ndarray) -> UpdateMetrics:
    """EPE, tracking terms and coverage of one update.

    Args:
        pts_xy: (N, 2) float, tracked positions in frame t (px).
        prev_pts_xy: (N, 2) float, the same tracks in frame t-1 (px).
        flow_px: (H, W, 2) float, ground-truth flow t-1 -> t (px).
        flow_mask: (H, W) integer, 0 where valid.
    """
    e = metrics.endpoint_errors(pts_xy, prev_pts_xy, flow_px, flow_mask)
    h, w = np.shape(flow_mask)
    c = metrics.coverage(pts_xy, e, w, h)
    return UpdateMetrics(epe_px=e, terms=metrics.tracking_terms(e), coverage=c,
                         r_cov=metrics.coverage_reward(c))


@dataclass(frozen=True)
class StepReward:
    """The reward of one decision step and every term, for logging."""

    reward: float
    r_track: float
    r_cov: float
    r_comp: float
    Q: float
    N_eff: float
    S: float
    F: float
    n_valid: int
    coverage: float
    tau_hat_ms: float      # modelled runtime on the coefficients' platform, summed over K
    D_s: float
    over_budget: bool
    n_updates: int

    def as_dict(self) -> dict[str, float | int | bool]:
        return asdict(self)


def budget_terms(tau_hat_ms: float, reward_cfg: RewardConfig,
                 runtime_cfg: RuntimeModelConfig) -> tuple[float, float, bool]:
    """(D_s, r_comp, over_budget) of a step whose modelled runtime is ``tau_hat_ms``."""
    d = runtime_model.overrun(tau_hat_ms, reward_cfg.s, runtime_cfg.beta0, reward_cfg.budget_ms)
    return d, runtime_model.comp_reward(d), d > 0.0


def combine(per_update: Sequence[UpdateMetrics], tau_hat_ms: float, reward_cfg: RewardConfig,
            runtime_cfg: RuntimeModelConfig) -> StepReward:
    """Assemble a step's reward from its updates' metrics and its modelled runtime."""
    if not per_update:
        raise ValueError("a decision step needs at least one frontend update")
    if len(per_update) == 1:  # the training env's K = 1: the mean of one value is that value
        only = per_update[0]
        mean = lambda f: float(f(only))  # noqa: E731
    else:
        mean = lambda f: float(np.mean([f(m) for m in per_update]))  # noqa: E731
    d, r_comp, over = budget_terms(tau_hat_ms, reward_cfg, runtime_cfg)
    r_track, r_cov = mean(lambda m: m.terms.r_track), mean(lambda m: m.r_cov)
    return StepReward(reward=r_track + r_cov + r_comp, r_track=r_track, r_cov=r_cov,
                      r_comp=r_comp, Q=mean(lambda m: m.terms.Q), N_eff=mean(lambda m: m.terms.N_eff),
                      S=mean(lambda m: m.terms.S), F=mean(lambda m: m.terms.F),
                      n_valid=int(round(mean(lambda m: m.terms.n_valid))),
                      coverage=mean(lambda m: m.coverage), tau_hat_ms=tau_hat_ms, D_s=d,
                      over_budget=over, n_updates=len(per_update))


def step_reward(updates: Sequence, flows_px: Sequence[np.ndarray],
                flow_masks: Sequence[np.ndarray], patch_size_px: int,
                reward_cfg: RewardConfig = RewardConfig(),
                runtime_cfg: RuntimeModelConfig = RuntimeModelConfig()) -> StepReward:
    """The reward of one decision step from the frontend's K updates and their ground truth.

    Args:
        updates: K frontend ``UpdateResult``s (uses ``pts``, ``prev_pts``, ``n_klt``,
            ``n_ransac``, ``N_ransac``; see :func:`correspondences`).
        flows_px: K (H, W, 2) ground-truth flows, the j-th from the frame before update j to it.
        flow_masks: K (H, W) masks, 0 where valid.
        patch_size_px: the KLT patch size applied in this step.
        reward_cfg, runtime_cfg: budget and runtime-model configs.
    """
    if not (len(updates) == len(flows_px) == len(flow_masks)):
        raise ValueError("updates, flows_px and flow_masks must have the same length")
    per = [update_metrics(*correspondences(u), f, m) for u, f, m in zip(updates, flows_px, flow_masks)]
    tau = runtime_model.step_runtime_ms(runtime_cfg, [u.n_klt for u in updates], patch_size_px,
                                        [u.n_ransac for u in updates], [u.N_ransac for u in updates])
    return combine(per, tau, reward_cfg, runtime_cfg)


def correspondences(update) -> tuple[np.ndarray, np.ndarray]:
    """(pts (M, 2), prev_pts (M, 2)) of the tracks an update carried over from the previous frame."""
    pts = np.asarray(update.pts, dtype=np.float64).reshape(-1, 2)
    prev = np.asarray(update.prev_pts, dtype=np.float64).reshape(-1, 2)
    keep = np.isfinite(prev).all(1)
    return pts[keep], prev[keep]

"""Piecewise-constant appearance-regime schedules (paper, "Appearance-Regime Switching"); pure numpy.

At the start of a sequence the first regime is drawn with probabilities ``p`` (default
[nominal 0.4, blur 0.3, blur_noise 0.3]) and held for ``L ~ U{L_min..L_max}`` loader steps
(both ends inclusive, default 16..64). Then a new regime is drawn that must differ from the
current one: we draw it from ``p`` renormalised over the other regimes (the paper says only that
it differs; renormalising keeps the relative odds of the remaining regimes), and hold it for a
fresh ``L``; and so on until the sequence ends (the last hold is cut at the end).

Sample, then apply: :func:`sample_segments` draws the whole schedule of a sequence from an explicit
``numpy.random.Generator`` into a record; the loader only reads it. Draw order per segment is
(regime, L), so the same seed gives the same schedule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vo_data.config import check_range
from vo_data.errors import UserError
from vo_data.regimes import Regime


@dataclass(frozen=True)
class ScheduleConfig:
    """Regime-switching settings.

    Attributes:
        regimes: the regimes in play, in the order of ``probabilities``.
        probabilities: first-draw probabilities, one per regime, summing to 1.
        min_hold, max_hold: bounds of the hold length L in loader steps (inclusive).
    """

    regimes: tuple[Regime, ...] = (Regime.NOMINAL, Regime.BLUR, Regime.BLUR_NOISE)
    probabilities: tuple[float, ...] = (0.4, 0.3, 0.3)
    min_hold: int = 16
    max_hold: int = 64

    def __post_init__(self) -> None:
        if len(self.regimes) == 0 or len(set(self.regimes)) != len(self.regimes):
            raise UserError(f"regimes = {[r.value for r in self.regimes]}: expected distinct regimes, at least one")
        if len(self.probabilities) != len(self.regimes):
            raise UserError(f"probabilities = {list(self.probabilities)}: expected one per regime "
                            f"({len(self.regimes)})")
        for i, p in enumerate(self.probabilities):
            check_range(f"probabilities[{i}]", p, 0.0, 1.0)
        if abs(sum(self.probabilities) - 1.0) > 1e-6:
            raise UserError(f"probabilities = {list(self.probabilities)}: expected a sum of 1")
        check_range("min_hold", self.min_hold, 1, 10**9)
        check_range("max_hold", self.max_hold, self.min_hold, 10**9)


@dataclass(frozen=True)
class Segment:
    """One hold of a schedule: frames [start, start + length) of the sequence show ``regime``."""

    start: int
    length: int
    regime: Regime


def switch_probabilities(cfg: ScheduleConfig, current: Regime) -> np.ndarray:
    """(n_regimes,) probabilities of the next regime: ``p`` with ``current`` removed, renormalised.

    With a single regime in play there is nothing to switch to and the current one continues.
    """
    p = np.asarray(cfg.probabilities, dtype=np.float64).copy()
    if len(cfg.regimes) == 1:
        return p
    p[cfg.regimes.index(current)] = 0.0
    total = p.sum()
    if total <= 0.0:  # every other regime has probability 0: pick among them uniformly
        p = np.ones_like(p)
        p[cfg.regimes.index(current)] = 0.0
        total = p.sum()
    return p / total


def sample_segments(n_frames: int, cfg: ScheduleConfig, rng: np.random.Generator) -> list[Segment]:
    """The schedule of one sequence of ``n_frames`` loader steps, as consecutive segments.

    Args:
        n_frames: steps in the sequence (> 0).
        cfg: switching settings.
        rng: the env's schedule generator (advanced by 2 draws per segment).

    Returns:
        Segments covering [0, n_frames) in order; every segment but the last has
        min_hold <= length <= max_hold, consecutive segments differ in regime (when more than one
        regime is in play).
    """
    if n_frames <= 0:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    segments: list[Segment] = []
    start = 0
    p = np.asarray(cfg.probabilities, dtype=np.float64)
    regime = cfg.regimes[int(rng.choice(len(cfg.regimes), p=p))]
    while start < n_frames:
        hold = int(rng.integers(cfg.min_hold, cfg.max_hold + 1))
        segments.append(Segment(start, min(hold, n_frames - start), regime))
        start += hold
        if start < n_frames:
            regime = cfg.regimes[int(rng.choice(len(cfg.regimes), p=switch_probabilities(cfg, regime)))]
    if len(cfg.regimes) == 1:  # merge the holds of a single-regime schedule into one segment
        segments = [Segment(0, n_frames, cfg.regimes[0])]
    return segments


def regime_per_frame(segments: list[Segment], cfg: ScheduleConfig) -> np.ndarray:
    """(n_frames,) int8 index into ``cfg.regimes`` of the regime shown at each loader step."""
    n = segments[-1].start + segments[-1].length
    out = np.empty(n, dtype=np.int8)
    for s in segments:
        out[s.start:s.start + s.length] = cfg.regimes.index(s.regime)
    return out

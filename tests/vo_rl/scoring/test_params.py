"""The action <-> parameter mapping (seed paper, Table I)."""

import numpy as np
import pytest

from vo_data.errors import UserError
from vo_rl.scoring import params as P


def test_grids_are_table_one():
    assert P.FAST_THRESHOLDS.tolist() == list(range(210))
    assert P.PATCH_SIZES_PX.tolist() == list(range(3, 42, 2))
    assert P.RANSAC_PX.size == 100
    assert P.RANSAC_PX[0] == 0.0 and P.RANSAC_PX[-1] == pytest.approx(3.0)
    assert P.RANSAC_PX[33] == pytest.approx(3.0 / 9.0)


def test_endpoints():
    lo = P.params_from_action([-1, -1, -1])
    hi = P.params_from_action([1, 1, 1])
    assert (lo.fast_threshold, lo.patch_size, lo.ransac_px) == (0, 3, 0.0)
    assert (hi.fast_threshold, hi.patch_size) == (209, 41)
    assert hi.ransac_px == pytest.approx(3.0)


def test_clipping_outside_unit_box():
    assert P.params_from_action([-5, -1.0001, -np.inf]) == P.params_from_action([-1, -1, -1])
    assert P.params_from_action([7, 1.5, np.inf]) == P.params_from_action([1, 1, 1])


def test_rejects_nan_and_wrong_shape():
    with pytest.raises(UserError):
        P.params_from_action([0.0, np.nan, 0.0])
    with pytest.raises(UserError):
        P.params_from_action([0.0, 0.0])


def test_uniform_bins_patch_size():
    # 20 patch sizes: bin k is [-1 + k/10, -1 + (k+1)/10) -> 3 + 2k.
    for k in range(20):
        left, right = -1 + k / 10, -1 + (k + 1) / 10
        assert P.params_from_action([0, left + 1e-9, 0]).patch_size == 3 + 2 * k
        assert P.params_from_action([0, right - 1e-9, 0]).patch_size == 3 + 2 * k


def test_uniform_bins_equal_width():
    a = np.linspace(-1, 1, 210 * 100 + 1)[:-1] + 1e-6  # 100 samples per FAST bin
    counts = np.bincount([P.index_from_action([x, 0, 0])[0] for x in a], minlength=210)
    assert counts.min() >= 99 and counts.max() <= 101


def test_monotone_and_surjective():
    a = np.linspace(-1, 1, 4001)
    ps = [P.params_from_action([x, x, x]) for x in a]
    fast = np.array([p.fast_threshold for p in ps])
    patch = np.array([p.patch_size for p in ps])
    rho = np.array([p.ransac_px for p in ps])
    for v in (fast, patch, rho):
        assert np.all(np.diff(v) >= 0)
    assert set(fast) == set(range(210))
    assert set(patch) == set(range(3, 42, 2))
    assert len(set(rho)) == 100


def test_round_trip_every_grid_value():
    for i in range(210):
        p = P.params_from_index(i, i % 20, i % 100)
        a = P.action_from_params(p)
        assert np.all(np.abs(a) < 1)
        assert P.params_from_action(a) == p
        assert P.on_grid(p)


def test_action_round_trip_stays_in_bin():
    rng = np.random.default_rng(0)
    for a in rng.uniform(-1, 1, size=(200, 3)):
        p = P.params_from_action(a)
        a2 = P.action_from_params(p)
        assert P.params_from_action(a2) == p
        # the bin centre is within half a bin of the original action
        assert np.all(np.abs(a2 - a) <= 1.0 / np.array(P.GRID_SIZES) + 1e-12)


def test_snap_off_grid_value():
    # OpenVINS's default rho = 2.0 px lies between 3(80/99)^2 = 1.959 and 3(81/99)^2 = 2.008.
    p = P.FrontendParams(fast_threshold=20, patch_size=15, ransac_px=2.0)
    assert not P.on_grid(p)
    s = P.snap_params(p)
    assert s.ransac_px == pytest.approx(3 * (81 / 99) ** 2)
    assert (s.fast_threshold, s.patch_size) == (20, 15)


def test_bad_index():
    with pytest.raises(UserError):
        P.params_from_index(210, 0, 0)
    with pytest.raises(UserError):
        P.action_from_index(0, -1, 0)

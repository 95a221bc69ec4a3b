"""EPE, tracking terms and coverage against hand-computed cases (seed paper, RL-Training Rewards)."""

import math

import numpy as np
import pytest

from vo_rl.scoring import metrics as M


def _corner_flow():
    """A 4x5 flow whose x-component at the first 2x2 block is 1, 3 (row 0) and 5, 7 (row 1)."""
    flow = np.zeros((4, 5, 2), np.float32)
    flow[0, 0, 0], flow[0, 1, 0], flow[1, 0, 0], flow[1, 1, 0] = 1, 3, 5, 7
    flow[0, 0, 1], flow[0, 1, 1], flow[1, 0, 1], flow[1, 1, 1] = -2, -2, 2, 2
    return flow, np.zeros((4, 5), np.uint8)


def test_bilinear_hand_computed():
    flow, mask = _corner_flow()
    f, ok = M.sample_flow_bilinear(flow, mask, np.array([[0.25, 0.5], [0.0, 0.0], [1.0, 1.0]]))
    assert ok.all()
    # x: 0.5 * (0.75*1 + 0.25*3) + 0.5 * (0.75*5 + 0.25*7) = 0.75 + 2.75; y: halfway -2 -> 2
    assert f[0] == pytest.approx([3.5, 0.0])
    assert f[1] == pytest.approx([1.0, -2.0])
    assert f[2] == pytest.approx([7.0, 2.0])


def test_bilinear_exact_on_affine_field():
    h, w = 9, 13
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    flow = np.stack([0.3 + 0.1 * xx - 0.2 * yy, -1.0 + 0.05 * xx + 0.4 * yy], -1).astype(np.float32)
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(0, w - 1, 50), rng.uniform(0, h - 1, 50)]
    f, ok = M.sample_flow_bilinear(flow, np.zeros((h, w), np.uint8), pts)
    assert ok.all()
    exp = np.c_[0.3 + 0.1 * pts[:, 0] - 0.2 * pts[:, 1], -1.0 + 0.05 * pts[:, 0] + 0.4 * pts[:, 1]]
    np.testing.assert_allclose(f, exp, atol=1e-5)


def test_drops_samples_next_to_invalid_flow():
    flow, mask = _corner_flow()
    mask[1, 1] = 10  # occluded
    pts = np.array([[0.25, 0.5],   # neighbours include (1,1): dropped
                    [1.5, 0.5],    # neighbours (1,0),(2,0),(1,1),(2,1): dropped
                    [2.5, 0.5],    # neighbours (2..3, 0..1): kept
                    [0.5, 2.5]])   # rows 2..3: kept
    _, ok = M.sample_flow_bilinear(flow, mask, pts)
    assert ok.tolist() == [False, False, True, True]
    flow2, mask2 = _corner_flow()
    flow2[3, 1, 1] = np.nan       # non-finite flow is invalid too
    _, ok2 = M.sample_flow_bilinear(flow2, mask2, pts)
    assert ok2.tolist() == [True, True, True, False]


def test_drops_samples_outside_image():
    flow, mask = _corner_flow()  # W = 5, H = 4
    pts = np.array([[-0.1, 1.0], [4.0, 1.0], [4.1, 1.0], [1.0, 3.0], [1.0, 3.2], [np.nan, 1.0]])
    f, ok = M.sample_flow_bilinear(flow, mask, pts)
    assert ok.tolist() == [False, True, False, True, False, False]
    assert np.isnan(f[~ok]).all()


def test_endpoint_error():
    flow, mask = _corner_flow()
    prev = np.array([[0.25, 0.5], [3.0, 2.0], [-1.0, 0.0]])
    # flow at prev[0] = (3.5, 0), at prev[1] = (0, 0)
    pts = np.array([[0.25 + 3.5 + 3.0, 0.5 + 4.0], [3.0, 2.0], [0.0, 0.0]])
    e = M.endpoint_errors(pts, prev, flow, mask)
    assert e[0] == pytest.approx(5.0)
    assert e[1] == pytest.approx(0.0)
    assert math.isnan(e[2])


def test_no_tracks():
    t = M.tracking_terms(np.array([]))
    assert (t.n_valid, t.Q, t.N_eff, t.S, t.F) == (0, 0.0, 0.0, 1.0, 1.0)
    assert t.r_track == pytest.approx(-8.0)
    # only invalid correspondences is the same as none
    assert M.tracking_terms(np.array([np.nan, np.nan])) == t


def test_many_perfect_tracks():
    t = M.tracking_terms(np.zeros(40))
    assert (t.Q, t.N_eff, t.S, t.F, t.r_track) == (1.0, 40.0, 0.0, 0.0, 1.0)


def test_few_mediocre_tracks():
    t = M.tracking_terms(np.full(10, 3.0))
    q = math.exp(-1.0)
    s = (30 - 10 * q) / 30
    assert t.Q == pytest.approx(q) and t.N_eff == pytest.approx(10 * q)
    assert t.S == pytest.approx(s) and t.F == 1.0
    assert t.r_track == pytest.approx(q - 3 * s * s - 5)


def test_failure_threshold_and_cap():
    assert M.tracking_terms(np.zeros(8)).F == 0.0
    assert M.tracking_terms(np.zeros(7)).F == 1.0
    assert M.quality(np.array([50.0]))[0] == pytest.approx(math.exp(-20 / 3))
    assert M.quality(np.array([20.0]))[0] == M.quality(np.array([1e9]))[0]


def test_coverage_cells_and_gate():
    w = h = 64  # cells of 8 px; pixel centres at integers, so cell 0 is [-0.5, 7.5)
    pts = np.array([[7.4, 0.0], [7.6, 0.0], [63.0, 63.0], [30.0, 30.0], [31.0, 30.0], [40.0, 1.0]])
    e = np.array([0.0, 4.99, 1.0, 2.0, 2.0, 5.0])  # the last one is not < 5 px
    assert M.coverage(pts, e, w, h) == pytest.approx(4 / 64)
    e2 = e.copy()
    e2[0] = np.nan
    assert M.coverage(pts, e2, w, h) == pytest.approx(3 / 64)
    assert M.coverage(np.zeros((0, 2)), np.zeros(0), w, h) == 0.0


def test_coverage_reward_saturates():
    assert M.coverage_reward(0.0) == 0.0
    assert M.coverage_reward(0.15) == pytest.approx(0.5)
    assert M.coverage_reward(0.3) == pytest.approx(1.0)
    assert M.coverage_reward(1.0) == 1.0
    # 20 of 64 cells (C = 0.3125 >= 0.3) saturate
    xs = (np.arange(20) % 8) * 8 + 3.0
    ys = (np.arange(20) // 8) * 8 + 3.0
    c = M.coverage(np.c_[xs, ys], np.zeros(20), 64, 64)
    assert c == pytest.approx(20 / 64) and M.coverage_reward(c) == 1.0


# -- the numba kernels against the numpy formulation they replace ---------------------------

def _epe_numpy(pts, prev, flow, mask):
    """endpoint_errors as numpy array operations: sample_flow_bilinear, then the norm."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    prev = np.asarray(prev, np.float64).reshape(-1, 2)
    f, valid = M.sample_flow_bilinear(flow, mask, prev)
    e = np.full(pts.shape[0], np.nan)
    if valid.any():
        e[valid] = np.linalg.norm(pts[valid] - (prev[valid] + f[valid]), axis=1)
    e[~np.isfinite(pts).all(1)] = np.nan
    return e


def _coverage_numpy(pts, e, width, height):
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(e) & (e < M.COVERAGE_EPE_PX) & np.isfinite(pts).all(1)
    p, g = pts[good], M.COVERAGE_GRID
    with np.errstate(invalid="ignore", over="ignore"):
        cx = np.floor((p[:, 0] + 0.5) * g / width).astype(np.int64)
        cy = np.floor((p[:, 1] + 0.5) * g / height).astype(np.int64)
    keep = (cx >= 0) & (cx < g) & (cy >= 0) & (cy < g)
    return np.unique(cy[keep] * g + cx[keep]).size / float(g * g)


def _random_case(rng, dtype):
    h, w = int(rng.integers(2, 40)), int(rng.integers(2, 40))
    flow = rng.normal(0, rng.choice([0.5, 5.0, 40.0]), (h, w, 2)).astype(dtype)
    bad = rng.random((h, w, 2)) < 0.02
    flow[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
    mask = np.where(rng.random((h, w)) < 0.05, rng.choice([1, 10, 100, 200], (h, w)), 0).astype(np.uint8)
    n = int(rng.integers(0, 60))
    prev = np.column_stack([rng.uniform(-2, w + 1, n), rng.uniform(-2, h + 1, n)])
    # points on pixel centres and on the last row/column, where the base is clamped
    on = rng.random(n) < 0.3
    prev[on] = np.column_stack([rng.integers(0, w, n), rng.integers(0, h, n)])[on]
    prev[rng.random(n) < 0.1, 0] = w - 1
    prev[rng.random(n) < 0.1, 1] = h - 1
    prev[rng.random(n) < 0.05] = np.nan
    pts = prev + rng.normal(0, 3, (n, 2))
    pts[rng.random(n) < 0.05, 1] = np.inf
    return pts, prev, flow, mask


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_endpoint_errors_equal_the_numpy_formulation_bit_for_bit(dtype):
    rng = np.random.default_rng(7)
    for _ in range(300):
        pts, prev, flow, mask = _random_case(rng, dtype)
        got, want = M.endpoint_errors(pts, prev, flow, mask), _epe_numpy(pts, prev, flow, mask)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        assert np.array_equal(got[~np.isnan(got)], want[~np.isnan(want)])


def test_coverage_equals_the_numpy_formulation():
    rng = np.random.default_rng(8)
    for _ in range(300):
        w, h = int(rng.integers(8, 700)), int(rng.integers(8, 700))
        n = int(rng.integers(0, 200))
        pts = np.column_stack([rng.uniform(-3, w + 2, n), rng.uniform(-3, h + 2, n)])
        pts[rng.random(n) < 0.05] = rng.choice([np.nan, np.inf, 1e300, -1e300])
        # exactly on cell edges: (x + 0.5) g / w an integer
        edge = rng.random(n) < 0.2
        pts[edge, 0] = rng.integers(0, 9, int(edge.sum())) * w / M.COVERAGE_GRID - 0.5
        e = rng.uniform(0, 8, n)
        e[rng.random(n) < 0.1] = np.nan
        e[rng.random(n) < 0.1] = M.COVERAGE_EPE_PX
        assert M.coverage(pts, e, w, h) == _coverage_numpy(pts, e, w, h)

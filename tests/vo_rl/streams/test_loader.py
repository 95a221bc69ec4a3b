"""Regime schedule statistics and the chunked, prefetching frame stream over tiny stores."""

from __future__ import annotations

from concurrent.futures import Future

import numpy as np
import pytest
from factories.coded_store import code as _code
from factories.coded_store import make_coded_store

from vo_data.errors import UserError
from vo_data.regimes import Regime
from vo_rl.streams.loader import LoaderConfig, RegimeStream
from vo_rl.streams.schedule import ScheduleConfig, regime_per_frame, sample_segments, switch_probabilities
from vo_rl.streams.splits import SplitConfig, resolve_split

REGIMES = (Regime.NOMINAL, Regime.BLUR, Regime.BLUR_NOISE)
P = np.array([0.4, 0.3, 0.3])


def _within(count: int, n: int, p: float, sigmas: float = 4.5) -> bool:
    return abs(count - n * p) <= sigmas * np.sqrt(n * p * (1 - p))


# ------------------------------------------------------------------ schedule (pure)
def test_first_draws_follow_p():
    cfg, rng = ScheduleConfig(), np.random.default_rng(123)
    n = 20000
    first = [cfg.regimes.index(sample_segments(200, cfg, rng)[0].regime) for _ in range(n)]
    counts = np.bincount(first, minlength=3)
    for c, p in zip(counts, P):
        assert _within(int(c), n, float(p)), counts


def test_holds_bounds_and_uniform_and_never_the_same_regime():
    cfg, rng = ScheduleConfig(), np.random.default_rng(7)
    holds, pairs = [], np.zeros((3, 3), int)
    for _ in range(400):
        segs = sample_segments(3000, cfg, rng)
        assert segs[0].start == 0 and segs[-1].start + segs[-1].length == 3000
        for a, b in zip(segs, segs[1:]):
            assert b.start == a.start + a.length
            assert a.regime != b.regime
            pairs[cfg.regimes.index(a.regime), cfg.regimes.index(b.regime)] += 1
        holds += [s.length for s in segs[:-1]]       # the last hold is cut by the sequence end
    holds = np.asarray(holds)
    assert holds.min() == 16 and holds.max() == 64
    values, counts = np.unique(holds, return_counts=True)
    assert list(values) == list(range(16, 65))      # every L in U{16..64} occurs
    for c in counts:                                # and each about 1/49 of the time
        assert _within(int(c), holds.size, 1 / 49)
    # switches follow p renormalised over the other regimes
    assert np.all(np.diag(pairs) == 0)
    for i in range(3):
        expect = P.copy()
        expect[i] = 0
        expect /= expect.sum()
        row = pairs[i]
        for j in range(3):
            if j != i:
                assert _within(int(row[j]), int(row.sum()), float(expect[j])), (i, row)


def test_same_seed_same_schedule_other_seed_differs():
    cfg = ScheduleConfig()
    a = regime_per_frame(sample_segments(500, cfg, np.random.default_rng(5)), cfg)
    b = regime_per_frame(sample_segments(500, cfg, np.random.default_rng(5)), cfg)
    c = regime_per_frame(sample_segments(500, cfg, np.random.default_rng(6)), cfg)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_switch_probabilities_and_config_errors():
    cfg = ScheduleConfig()
    np.testing.assert_allclose(switch_probabilities(cfg, Regime.NOMINAL), [0, 0.5, 0.5])
    np.testing.assert_allclose(switch_probabilities(cfg, Regime.BLUR), [4 / 7, 0, 3 / 7])
    single = ScheduleConfig(regimes=(Regime.BLUR,), probabilities=(1.0,))
    assert [s.regime for s in sample_segments(300, single, np.random.default_rng(0))] == [Regime.BLUR]
    with pytest.raises(UserError, match="sum of 1"):
        ScheduleConfig(probabilities=(0.5, 0.3, 0.3))
    with pytest.raises(UserError, match="max_hold"):
        ScheduleConfig(min_hold=10, max_hold=5)


# ------------------------------------------------------------------ stream over stores
@pytest.fixture
def coded_store(tmp_path):
    return make_coded_store(tmp_path / "coded.zarr")


@pytest.mark.parametrize("prefetch", [True, False])
def test_stream_frames_regimes_and_flow_are_consistent(coded_store, prefetch):
    refs = resolve_split([coded_store], SplitConfig(), "train")
    assert [r.key for r in refs] == ["Coded/Data_easy/P000", "Coded/Data_easy/P001"]
    assert [r.offset for r in refs] == [0, 50]
    stream = RegimeStream(refs, LoaderConfig(prefetch=prefetch), seed=(3, 0))
    expect_frame, seq_regimes, n_seq = 0, [], 0
    for _ in range(600):
        f = stream.next()
        ti = int(f.ref.key[-3:])
        if f.new_sequence:
            assert f.frame == 0 and f.flow_px is None
            if seq_regimes:  # the finished sequence's regime series obeyed the schedule rules
                _check_series(seq_regimes)
            seq_regimes, expect_frame, n_seq = [], 0, n_seq + 1
        assert f.frame == expect_frame
        ri = REGIMES.index(f.regime)
        assert f.gray.shape == (8, 8) and f.gray.dtype == np.uint8
        assert np.all(f.gray == _code(ti, f.frame, ri))        # image of this frame in this regime
        if f.frame > 0:
            assert np.all(f.flow_px == f.frame - 1)            # flow (frame-1 -> frame) carries on
        assert f.split_index == f.ref.offset + f.frame
        seq_regimes.append(ri)
        expect_frame += 1
    assert n_seq >= 12


def _check_series(series):
    runs = []
    for r in series:
        if runs and runs[-1][0] == r:
            runs[-1][1] += 1
        else:
            runs.append([r, 1])
    for (a, la), (b, _) in zip(runs, runs[1:]):
        assert a != b and 16 <= la <= 64


def test_stream_regime_statistics_over_many_steps(tmp_path):
    store = make_coded_store(tmp_path / "long.zarr", n_frames=(300, 200), chunk_frames=16)
    refs = resolve_split([store], SplitConfig(), "train")
    first, holds = [], []
    for env in range(4):
        stream = RegimeStream(refs, LoaderConfig(), seed=(11, env))
        run = None
        for _ in range(4000):
            f = stream.next()
            r = REGIMES.index(f.regime)
            if f.new_sequence:
                first.append(r)
                run = [r, 0]
            elif r != run[0]:
                holds.append(run[1])
                run = [r, 0]
            run[1] += 1
    holds = np.asarray(holds)
    assert holds.min() >= 16 and holds.max() <= 64 and holds.size > 200
    counts = np.bincount(first, minlength=3)
    for c, p in zip(counts, P):
        assert _within(int(c), len(first), float(p)), counts


def test_same_seed_same_stream_and_reseed_restarts(coded_store):
    refs = resolve_split([coded_store], SplitConfig(), "train")
    def run(stream, n=200):
        return [(f.ref.key, f.frame, f.regime, int(f.gray[0, 0])) for f in (stream.next() for _ in range(n))]
    a = run(RegimeStream(refs, seed=(1, 2)))
    assert a == run(RegimeStream(refs, seed=(1, 2)))
    assert a != run(RegimeStream(refs, seed=(1, 3)))
    s = RegimeStream(refs, seed=(1, 2))
    run(s, 77)
    s.reseed((1, 2))
    assert run(s) == a


def test_reads_whole_chunks_and_prefetches_the_next(coded_store, monkeypatch):
    from vo_rl.streams import loader

    # Records what was loaded and what was requested for background loading; the assertions wait
    # for every in-flight load first, so they hold however the prefetch thread is scheduled.
    loads, requests = [], []
    real_load, real_request = loader.ChunkReader._load, loader.ChunkReader.request
    monkeypatch.setattr(loader.ChunkReader, "_load",
                        lambda self, k: (loads.append((self._array.path, k)), real_load(self, k))[1])
    monkeypatch.setattr(loader.ChunkReader, "request",
                        lambda self, k: (requests.append((self._array.path, k)), real_request(self, k))[1])
    refs = resolve_split([coded_store], SplitConfig(train=("*/P000",)), "train")
    stream = RegimeStream(refs, LoaderConfig(shuffle=False), seed=0)
    for _ in range(9):
        f = stream.next()
    readers = list(stream._current.readers.values())
    reader = stream._current.readers[f.regime.array_path]
    assert reader.chunk_len == 8
    assert max(reader.cached_chunks()) <= 2 and len(reader.cached_chunks()) <= 2  # never the whole trajectory
    flow_requests = [k for p, k in requests if p.endswith("flow_px")]
    assert 1 in flow_requests                        # the next chunk was asked for ahead of use
    for r in readers:                                # let in-flight loads finish before counting
        for chunk in list(r._chunks.values()):
            if isinstance(chunk, Future):
                chunk.result()
    flow_loads = [k for p, k in loads if p.endswith("flow_px")]
    assert len(flow_loads) == len(set(flow_loads))  # each chunk read once
    assert 1 in flow_loads                          # ... and read by the prefetch thread


def test_split_errors(coded_store):
    with pytest.raises(UserError, match="matches no complete trajectory"):
        resolve_split([coded_store], SplitConfig(train=("Nope/*",)), "train")
    with pytest.raises(UserError, match="both train and test"):
        resolve_split([coded_store], SplitConfig(train=("*",), test=("*/P001",)), "test")
    refs = resolve_split([coded_store], SplitConfig(test=("*/P001",)), "train")
    assert [r.key for r in refs] == ["Coded/Data_easy/P000"]


def test_two_stores_give_one_split(tmp_path):
    a = make_coded_store(tmp_path / "a.zarr", n_frames=(20,), rate_hz=10.0)
    b = make_coded_store(tmp_path / "b.zarr", n_frames=(40,), rate_hz=20.0)
    refs = resolve_split([a, b], SplitConfig(train=("*/P000",)), "train")
    assert [(r.rate_hz, r.n_frames, r.offset) for r in refs] == [(10.0, 20, 0), (20.0, 40, 20)]

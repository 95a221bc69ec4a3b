"""Linear probe of the embeddings: constructed separable / inseparable cases, and reading the caches."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import make_fixture_store

from vo_data.errors import UserError

REGIMES = ("nominal", "blur", "blur_noise")


def constructed(rng, n_per_traj, trajs, sep, dim=16, same_nominal_blur=False):
    """Embeddings of ``trajs`` trajectories: per frame a random base, plus a per-regime offset of
    size ``sep`` along a fixed direction (``same_nominal_blur``: nominal and blur identical)."""
    from vo_rl.encoder.probe import Embeddings

    dirs = rng.normal(size=(3, dim))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    if same_nominal_blur:
        dirs[1] = dirs[0]
    xs, ys, gs, rs = [], [], [], []
    for t in range(trajs):
        base = rng.normal(size=(n_per_traj, dim))
        for k in range(3):
            xs.append((base + sep * dirs[k]).astype(np.float32))
            ys.append(np.full(n_per_traj, k))
            gs.append(np.full(n_per_traj, f"E{t}/Data_hard/P000", dtype=object))
            rs.append(np.full(n_per_traj, 10.0 if t % 2 else 20.0))
    return Embeddings(np.concatenate(xs), np.concatenate(ys), np.concatenate(gs), np.concatenate(rs), REGIMES)


@pytest.mark.parametrize("model", ["ridge", "logistic"])
def test_separable_regimes_are_found_everywhere(model):
    from vo_rl.encoder.probe import evaluate_probe, fit_probe

    rng = np.random.default_rng(0)
    train, test = constructed(rng, 40, 4, sep=12.0), None
    rng_test = np.random.default_rng(0)  # same regime directions, new frames
    test = constructed(rng_test, 30, 2, sep=12.0)
    pipe, reg = fit_probe(train, model)
    res = evaluate_probe(pipe, reg, train, test, model)
    assert res["cv"] == "grouped by trajectory"
    assert res["test_accuracy"] == 1.0 and all(v == 1.0 for v in res["test_per_regime"].values())
    assert np.trace(np.array(res["test_confusion"])) == len(test.y)
    assert set(res["test_per_rate"]) == {"10", "20"}


def test_identical_regimes_cannot_both_be_recognised():
    """Nominal and blur embeddings identical frame by frame: each frame's two copies get one label,
    so at most one is right; the accuracies of the two classes sum to at most 1. blur_noise stays
    separable."""
    from vo_rl.encoder.probe import evaluate_probe, fit_probe

    train = constructed(np.random.default_rng(1), 40, 4, sep=12.0, same_nominal_blur=True)
    test = constructed(np.random.default_rng(1), 30, 2, sep=12.0, same_nominal_blur=True)
    pipe, reg = fit_probe(train, "ridge")
    res = evaluate_probe(pipe, reg, train, test, "ridge")
    acc = res["test_per_regime"]
    assert acc["nominal"] + acc["blur"] <= 1.0 + 1e-12
    assert acc["blur_noise"] == 1.0
    # independent recount of one accuracy from the confusion matrix
    c = np.array(res["test_confusion"])
    assert acc["blur"] == pytest.approx(c[1, 1] / c[1].sum())


def test_probe_reads_each_regimes_cache_under_its_label(tmp_path, encoder_dir):
    from vo_data import store as vstore
    from vo_data.regimes import Regime
    from vo_rl.encoder.embed import embed_store
    from vo_rl.encoder.model import embed_gray, load_encoder
    from vo_rl.encoder.probe import ProbeConfig, load_embeddings, probe
    from vo_rl.streams.splits import SplitConfig, resolve_split

    store = make_fixture_store(tmp_path / "s", trajectories=2, frames=10, size=64)
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"train": {"splits": {"train": ["*/P000"], "test": ["*/P001"]}}}))
    with pytest.raises(UserError, match="no current embedding cache"):
        probe(ProbeConfig(data=(store,), encoder=encoder_dir, out=str(tmp_path / "out"), config=str(config)))
    embed_store(store, encoder_dir, show_progress=False)
    enc, enc_id = load_encoder(encoder_dir)
    refs = resolve_split([store], SplitConfig(train=("*/P000",), test=("*/P001",)), "test", tuple(Regime))
    emb = load_embeddings(refs, enc_id, tuple(Regime))
    assert emb.x.shape == (30, 128) and emb.y.tolist() == [0] * 10 + [1] * 10 + [2] * 10
    group = vstore.trajectory_group(vstore.open_store(store), refs[0].key)
    for k, regime in enumerate(Regime):
        frames = np.asarray(group[regime.array_path][:])
        np.testing.assert_array_equal(emb.x[emb.y == k], embed_gray(enc, frames))
    res = probe(ProbeConfig(data=(store,), encoder=encoder_dir, out=str(tmp_path / "out"), config=str(config)))
    on_disk = json.loads((tmp_path / "out" / "probe.json").read_text())
    assert on_disk["test_per_regime"] == res["test_per_regime"] and on_disk["n_test"] == 30
    assert "| **test** | all |" in (tmp_path / "out" / "probe.md").read_text()

"""The frozen CNN encoder: architecture, pooling, determinism, files and the embedding cache."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from factories.coded_store import REGIMES, make_coded_store

from vo_data import store as vstore
from vo_data.errors import UserError
from vo_rl.encoder.model import (
    EMBED_DIM,
    ImageEncoder,
    embed_gray,
    encoder_id,
    freeze,
    load_encoder,
    save_encoder,
)
from vo_rl.streams.loader import LoaderConfig, RegimeStream, embed_path, embedding_is_current
from vo_rl.streams.splits import SplitConfig, resolve_split


def _trained_like_encoder(seed: int = 0) -> ImageEncoder:
    """A random encoder whose batch-norm running statistics are not the defaults."""
    torch.manual_seed(seed)
    enc = ImageEncoder()
    enc.train()
    with torch.no_grad():
        for _ in range(3):
            enc(torch.rand(4, 1, 64, 80))
    return freeze(enc)


def test_architecture_is_the_papers():
    convs = [m for m in ImageEncoder().modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [16, 32, 64]
    assert [c.kernel_size for c in convs] == [(7, 7), (5, 5), (3, 3)]
    assert all(c.stride == (4, 4) for c in convs)
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in ImageEncoder().modules()) == 3


@pytest.mark.parametrize("hw", [(64, 64), (96, 128), (640, 640)])
def test_embedding_is_mean_and_max_of_the_last_map(hw):
    enc = _trained_like_encoder()
    gray = np.random.default_rng(1).integers(0, 256, hw, dtype=np.uint8)
    emb = embed_gray(enc, gray)
    assert emb.shape == (1, EMBED_DIM) and emb.dtype == np.float32
    with torch.no_grad():  # independent: run the conv stack by hand on x / 255
        x = torch.from_numpy(gray.astype(np.float32) / 255.0)[None, None]
        fmap = enc.features(x)[0].numpy()
    assert fmap.shape[0] == 64 and fmap.shape[1] == -(-(-(-hw[0] // 4) // 4) // 4)
    np.testing.assert_allclose(emb[0, :64], fmap.mean(axis=(1, 2)), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(emb[0, 64:], fmap.max(axis=(1, 2)))
    assert np.all(emb >= 0)  # after ReLU


def test_inference_is_deterministic_and_batch_independent():
    enc = _trained_like_encoder()
    frames = np.random.default_rng(2).integers(0, 256, (5, 48, 64), dtype=np.uint8)
    batch = embed_gray(enc, frames)
    singles = np.concatenate([embed_gray(enc, f) for f in frames])
    assert np.array_equal(batch, singles)
    assert np.array_equal(batch, embed_gray(enc, frames))
    assert not np.array_equal(batch[0], batch[1])


def test_save_load_roundtrip_and_id(tmp_path):
    enc = _trained_like_encoder()
    enc_id = save_encoder(enc, tmp_path / "enc", training={"steps": 1})
    assert len(enc_id) == 16 and enc_id == encoder_id(enc)
    meta = json.loads((tmp_path / "enc" / "encoder.json").read_text())
    assert meta["encoder_id"] == enc_id and meta["architecture"]["channels"] == [16, 32, 64]
    loaded, loaded_id = load_encoder(tmp_path / "enc")
    assert loaded_id == enc_id and not loaded.training
    assert all(not p.requires_grad for p in loaded.parameters())
    gray = np.random.default_rng(3).integers(0, 256, (40, 56), dtype=np.uint8)
    assert np.array_equal(embed_gray(loaded, gray), embed_gray(enc, gray))
    assert encoder_id(_trained_like_encoder(seed=1)) != enc_id


def test_tampered_or_missing_files_are_user_errors(tmp_path):
    enc = _trained_like_encoder()
    save_encoder(enc, tmp_path / "enc")
    state = torch.load(tmp_path / "enc" / "encoder.pt", weights_only=True)
    state["features.0.weight"] += 1e-3
    torch.save(state, tmp_path / "enc" / "encoder.pt")
    with pytest.raises(UserError, match="hash"):
        load_encoder(tmp_path / "enc")
    with pytest.raises(UserError, match="encoder.json"):
        load_encoder(tmp_path / "nothing")


def _random_image_store(path):
    """Coded store, then its regime images overwritten with random texture (through the store API)."""
    url = make_coded_store(path, n_frames=(20, 13), size=32, chunk_frames=8)
    root = vstore.open_store(url, "r+")
    rng = np.random.default_rng(4)
    for key in vstore.list_trajectories(root):
        g = root[key]
        for r in REGIMES:
            arr = g[r.array_path]
            vstore.write_frames(arr, 0, rng.integers(0, 256, arr.shape, dtype=np.uint8))
    return url


def test_embedding_cache_equals_live_inference(tmp_path):
    from vo_rl.encoder.embed import embed_store

    url = _random_image_store(tmp_path / "s.zarr")
    enc = _trained_like_encoder()
    enc_dir = tmp_path / "enc"
    enc_id = save_encoder(enc, enc_dir)
    report = embed_store(url, enc_dir, show_progress=False)
    assert len(report.written) == 2 * 3 and report.frames == 3 * 33
    refs = resolve_split([url], SplitConfig(), "train")
    stream = RegimeStream(refs, LoaderConfig(), seed=0, encoder_id=enc_id)
    live, _ = load_encoder(enc_dir)
    for _ in range(80):
        f = stream.next()
        assert f.embedding is not None and f.embedding.dtype == np.float32
        assert np.array_equal(f.embedding, embed_gray(live, np.asarray(f.gray))[0])
    # a rerun skips everything; an interrupted cache array is rebuilt
    again = embed_store(url, enc_dir, show_progress=False)
    assert again.written == [] and len(again.skipped) == 6
    g = vstore.open_store(url, "r+")["Coded/Data_easy/P000"]
    arr = g[embed_path(enc_id, REGIMES[1])]
    before = np.asarray(arr[:])
    arr.update_attributes({"complete": False})
    vstore.write_frames(arr, 0, np.zeros(arr.shape, np.float32))
    third = embed_store(url, enc_dir, show_progress=False)
    assert third.written == [("Coded/Data_easy/P000", "blur")]
    g = vstore.open_store(url, "r")["Coded/Data_easy/P000"]
    assert np.array_equal(np.asarray(g[embed_path(enc_id, REGIMES[1])][:]), before)
    # the stream rebuilt with other parameters (other attrs): its cache is stale, for the loader
    # (which then has no embedding to offer) and for the next embed run (which recomputes it)
    g = vstore.open_store(url, "r+")["Coded/Data_easy/P000"]
    g[REGIMES[2].array_path].update_attributes({"exposure_ms": 99.0})
    assert not embedding_is_current(g, enc_id, REGIMES[2]) and embedding_is_current(g, enc_id, REGIMES[0])
    stream = RegimeStream(refs, LoaderConfig(), seed=0, encoder_id=enc_id)
    seen: dict = {}
    for _ in range(600):
        f = stream.next()
        seen.setdefault((f.ref.key, f.regime), set()).add(f.embedding is not None)
    stale = ("Coded/Data_easy/P000", REGIMES[2])
    assert all(v == ({False} if k == stale else {True}) for k, v in seen.items()), seen
    assert stale in seen
    fourth = embed_store(url, enc_dir, show_progress=False)
    assert fourth.written == [("Coded/Data_easy/P000", REGIMES[2].value)]


# ------------------------------------------------------------------ bandit pretraining
def test_drift_reward_is_minus_mean_capped_epe():
    from types import SimpleNamespace

    from vo_rl.encoder.pretrain import drift_reward

    h, w = 40, 50
    flow = np.zeros((h, w, 2), np.float32)
    flow[..., 0] = 1.5                                  # every pixel moves 1.5 px right
    mask = np.zeros((h, w), np.uint8)
    prev = np.array([[10.0, 10.0], [20.0, 15.0], [30.0, 25.0]])
    pts = prev + [[1.5, 0.0], [1.5, 3.0], [41.5, 0.0]]  # errors 0, 3, 40 (capped at 20)
    upd = SimpleNamespace(pts=pts, prev_pts=prev)
    assert drift_reward(upd, flow, mask, 20.0) == pytest.approx(-(0 + 3 + 20) / 3)
    mask[:] = 100                                       # no valid ground truth: -cap
    assert drift_reward(upd, flow, mask, 20.0) == -20.0


def test_bandit_env_and_pretraining_end_to_end(fixture_store, tmp_path):
    import warnings

    from gymnasium.utils.env_checker import check_env

    from vo_rl.encoder.pretrain import PatchSizeBandit, PretrainConfig, pretrain_encoder

    refs = resolve_split([fixture_store], SplitConfig(), "train")
    env = PatchSizeBandit(refs, PretrainConfig(), seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert obs["image"].shape == (1, 96, 96) and obs["image"].dtype == np.uint8
    _, r, term, trunc, info = env.step(np.array([0.0], np.float32))
    assert term and not trunc and -20.0 <= r <= 0.0 and info["patch_size"] == 23  # bin 10 of 20: 3 + 2 * 10
    cfg = PretrainConfig(steps=48, learning_starts=16, batch_size=8, buffer_size=64, device="cpu")
    enc_id = pretrain_encoder([fixture_store], cfg, tmp_path / "enc", progress=False)
    enc, loaded_id = load_encoder(tmp_path / "enc")
    assert loaded_id == enc_id and not enc.training
    meta = json.loads((tmp_path / "enc" / "encoder.json").read_text())
    assert meta["training"]["trajectories"] == ["Fixture/Data_easy/P000", "Fixture/Data_easy/P001"]
    # the saved weights are trained ones: batch-norm statistics moved away from their init
    assert not torch.allclose(enc.features[1].running_mean, torch.zeros(16))
    mtime = (tmp_path / "enc" / "encoder.pt").stat().st_mtime_ns
    assert pretrain_encoder([fixture_store], cfg, tmp_path / "enc", progress=False) == enc_id
    assert (tmp_path / "enc" / "encoder.pt").stat().st_mtime_ns == mtime   # rerun: nothing redone
    with pytest.raises(UserError, match="already holds"):
        pretrain_encoder([fixture_store], dataclasses.replace(cfg, steps=49), tmp_path / "enc",
                         progress=False)

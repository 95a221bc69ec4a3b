"""Packed policies (``policies/<run>/``): they load like the run and choose the same actions."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import make_fixture_store
from factories.tiny_run import train_run, write_config

from vo_data.errors import UserError


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    import torch

    from vo_rl.encoder.model import ImageEncoder, save_encoder

    root = tmp_path_factory.mktemp("pack")
    store = make_fixture_store(root / "s10", trajectories=2, frames=12, size=64)
    torch.manual_seed(0)
    save_encoder(ImageEncoder(), root / "encoder")
    config = write_config(root / "train.yaml", root / "encoder")
    run = train_run([store], config, root / "runs" / "rl_seed0")
    twin = root / "runs" / "rl_seed1"
    shutil.copytree(run, twin)
    return {"root": root, "store": store, "config": config, "run": run, "twin": twin}


def _play(setup, run_dir):
    from vo_rl.rl.rollout import PolicyController, play
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    tc = load_train_config(setup["config"])
    refs = resolve_split([setup["store"]], tc.splits, "test")
    ctl = PolicyController(run_dir)
    recs = play(refs, tc.env, 5, ctl, encoder_id=ctl.encoder_id, embed=ctl.embed)
    return [(r["fast_threshold"], r["patch_size"], r["ransac_px"], r["regime"]) for r in recs]


def _raw(run_dir, gray):
    """(embedding of ``gray``, actor output on an observation built from it) of a run's policy."""
    import numpy as np
    import torch

    from vo_rl.rl.rollout import PolicyController

    ctl = PolicyController(run_dir)
    e = ctl.embed(gray)
    obs = np.zeros(ctl.env_json["obs_dim"], np.float32)
    obs[: e.size] = e
    with torch.no_grad():
        return e, ctl.actor(torch.from_numpy(obs[None])).numpy()[0]


GRAY = (np.arange(64 * 64).reshape(64, 64) * 37 % 251).astype(np.uint8)


def test_packed_policy_loads_and_acts_like_the_run(setup, tmp_path):
    from vo_rl.evaluation.evaluate import parse_method
    from vo_rl.rl.pack import pack_runs

    out = tmp_path / "policies"
    manifest = pack_runs([setup["run"], setup["twin"]], out)
    packed = out / "rl_seed0"
    # one shared encoder; no checkpoints, no tensorboard logs, no encoder copy per run
    assert manifest["shared_encoder"] == "encoder" and (out / "encoder" / "encoder.pt").is_file()
    assert sorted(p.name for p in packed.iterdir()) == sorted(
        ["model.zip", "env.json", "config.yaml", "final.json", "run.json", "split.json"])
    assert json.loads((packed / "env.json").read_text())["encoder_dir"] == "../encoder"
    assert (packed / "model.zip").read_bytes() == (setup["run"] / "model.zip").read_bytes()
    original = _play(setup, setup["run"])
    assert _play(setup, packed) == original
    (e0, a0), (e1, a1) = _raw(setup["run"], GRAY), _raw(packed, GRAY)
    assert np.array_equal(e0, e1) and np.array_equal(a0, a1)
    assert len(original) == 12
    m_packed = parse_method(str(packed))
    assert (m_packed.kind, m_packed.trained_s, m_packed.name) == ("rl", 1.0, "rl")
    assert [e["name"] for e in manifest["runs"]] == ["rl_seed0", "rl_seed1"]
    assert manifest["runs"][0]["files"]["model.zip"] == manifest["runs"][1]["files"]["model.zip"]


def test_pack_is_idempotent_and_drops_runs_no_longer_given(setup, tmp_path):
    from vo_rl.rl.pack import pack_runs

    out = tmp_path / "policies"
    pack_runs([setup["run"], setup["twin"]], out)
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.rglob("*") if p.is_file()}
    pack_runs([setup["run"], setup["twin"]], out)
    after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.rglob("*") if p.is_file()}
    assert after == before                      # same bytes, nothing rewritten
    (out / "mine").mkdir()
    pack_runs([setup["run"]], out)
    assert not (out / "rl_seed1").exists() and (out / "rl_seed0" / "model.zip").is_file()
    assert (out / "mine").is_dir()              # only what an earlier pack listed is removed


def test_runs_with_different_encoders_keep_their_own(setup, tmp_path):
    import torch

    from vo_rl.encoder.model import ImageEncoder, save_encoder
    from vo_rl.rl.pack import pack_runs

    other = tmp_path / "runs" / "rl_other"
    shutil.copytree(setup["run"], other)
    torch.manual_seed(1)
    shutil.rmtree(other / "encoder")
    enc_id = save_encoder(ImageEncoder(), other / "encoder")
    env = json.loads((other / "env.json").read_text())
    (other / "env.json").write_text(json.dumps(dict(env, encoder_id=enc_id)))
    out = tmp_path / "policies"
    manifest = pack_runs([setup["run"], other], out)
    assert manifest["shared_encoder"] is None and not (out / "encoder").exists()
    for name in ("rl_seed0", "rl_other"):
        assert json.loads((out / name / "env.json").read_text())["encoder_dir"] == "encoder"
        assert (out / name / "encoder" / "encoder.json").is_file()
    assert _play(setup, out / "rl_other") == _play(setup, other)
    (e_other, a_other), (e_packed, a_packed) = _raw(other, GRAY), _raw(out / "rl_other", GRAY)
    assert np.array_equal(e_other, e_packed) and np.array_equal(a_other, a_packed)
    assert not np.array_equal(e_other, _raw(setup["run"], GRAY)[0])   # the encoders do differ


def test_unfinished_run_is_one_clear_error(setup, tmp_path):
    from vo_rl.rl.pack import pack_runs

    half = tmp_path / "rl_half"
    shutil.copytree(setup["run"], half)
    (half / "final.json").unlink()
    with pytest.raises(UserError, match=r"rl_half: \['final.json'\] missing"):
        pack_runs([half], tmp_path / "policies")
    with pytest.raises(UserError, match="given twice"):
        pack_runs([setup["run"], setup["run"]], tmp_path / "policies")

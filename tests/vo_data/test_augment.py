"""The augment stage: aligned regime streams, parameters in attrs, determinism, resume, CLI errors."""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import sigkill_when

from vo_data import store
from vo_data.errors import UserError
from vo_data.regimes import Regime
from vo_data.stages import augment as aug
from vo_data.stages.augment import AugmentConfig, augment

RATE_HZ = 10.0
FLOW_PX = 24.0  # per frame interval, horizontal: 3 px over a 12.5 ms exposure at 10 Hz
# Whether flow j (frame j -> j+1) moves, cyclically; frames 5 and 6 have no motion on either side.
MOVING = (True, True, True, True, False, False, False, True, True)


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 256, (h // 4, w // 4, 3), dtype=np.uint8), (w, h),
                      interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(base, (0, 0), 0.7)


def make_store(path: Path, n_traj: int = 1, frames: int = 10, h: int = 48, w: int = 64,
               chunk_frames: int = 4) -> str:
    """A tiny store: each trajectory pans a periodic texture (np.roll) by FLOW_PX per moving interval."""
    root = store.create_store(path)
    for k in range(n_traj):
        tex = _texture(h, w, seed=k)
        step = np.array([FLOW_PX if MOVING[j % len(MOVING)] else 0.0 for j in range(frames - 1)])
        shift = np.concatenate([[0.0], np.cumsum(step)])
        rgb = np.stack([np.roll(tex, int(s), axis=1) for s in shift])
        flow = np.zeros((frames - 1, h, w, 2), np.float32)
        flow[..., 0] = step[:, None, None]
        mask = np.zeros((frames - 1, h, w), np.uint8)
        mask[:, :, :3] = 100  # a strip "out of view": takes its neighbours' motion
        attrs = {"rate_hz": RATE_HZ, "width": w, "height": h, "K": np.eye(3).tolist(), "camera": "test",
                 "world_frame": "ned", "camera_axes": "opencv", "source": "test factory"}
        key = f"Env/Data_easy/P{k:03d}"
        group = store.begin_trajectory(root, key, attrs, store.base_arrays(frames, h, w), chunk_frames)
        store.write_frames(group["rgb"], 0, rgb)
        store.write_frames(group["flow_px"], 0, flow)
        store.write_frames(group["flow_mask"], 0, mask)
        store.write_frames(group["depth_m"], 0, np.ones((frames, h, w), np.float32))
        store.write_frames(group["T_world_cam"], 0, np.tile(np.eye(4), (frames, 1, 1)))
        store.write_frames(group["stamp_s"], 0, np.arange(frames) / RATE_HZ)
        store.mark_complete(group)
    return str(path)


def _streams(url: str) -> dict[str, dict[str, np.ndarray]]:
    root = store.open_store(url)
    return {key: {r.value: np.asarray(root[key][r.array_path][:]) for r in Regime
                  if store.is_array_complete(root[key], r.array_path)}
            for key in store.list_trajectories(root)}


def test_streams_are_frame_aligned_with_rgb(tmp_path):
    url = make_store(tmp_path / "s.zarr")
    # bilinear taps: the reference below integrates the linear interpolant of the frame
    report = augment(url, AugmentConfig(interpolation="linear"), show_progress=False)
    assert [o.status for o in report.outcomes] == ["augmented"]
    root = store.open_store(url)
    g = root["Env/Data_easy/P000"]
    rgb = np.asarray(g["rgb"][:]).astype(np.float64)
    s = _streams(url)["Env/Data_easy/P000"]
    for r in Regime:
        assert s[r.value].shape == rgb.shape[:3] and s[r.value].dtype == np.uint8
        attrs = g[r.array_path].attrs.asdict()
        assert attrs["complete"] is True and attrs["regime"] == r.value
    # nominal: OpenCV's RGB -> gray weights, computed independently (OpenCV rounds in fixed point).
    gray = rgb @ np.array([0.299, 0.587, 0.114])
    assert np.abs(s["nominal"] - gray).max() <= 1.0
    # blur: identical to nominal exactly where neither neighbouring interval moves (frames 5, 6),
    # visibly different where the frame moves: a one-frame shift would break both.
    for i in range(10):
        still = not MOVING[i - 1] if i > 0 else True
        still = still and (not MOVING[i] if i < 9 else True)
        same = np.array_equal(s["blur"][i], s["nominal"][i])
        assert same == still, i
    # Moving frame 2 (24 px per interval on both sides x 12.5 ms x 10 Hz = 3 px): the mean of the
    # periodic grey frame over horizontal shifts in [-1.5, 1.5] px in linear intensity, computed
    # here with np.roll and linear interpolation (away from the replicated border).
    lin = (cv2.cvtColor(rgb[2].astype(np.uint8), cv2.COLOR_RGB2GRAY) / 255.0) ** 2.2
    acc = np.zeros_like(lin)
    shifts = (np.arange(600) + 0.5) / 600 * 3.0 - 1.5
    for sh in shifts:
        k = int(np.floor(sh))
        frac = sh - k
        acc += (1 - frac) * np.roll(lin, -k, axis=1) + frac * np.roll(lin, -k - 1, axis=1)
    expected = np.rint(255 * (acc / len(shifts)) ** (1 / 2.2)).astype(np.uint8)
    inner = (slice(None), slice(4, -4))
    diff = np.abs(s["blur"][2][inner].astype(int) - expected[inner])
    assert diff.max() <= 2 and diff.mean() < 0.25  # taps vs dense integral, 1/32 px, rounding
    assert np.abs(s["nominal"][2][inner].astype(int) - expected[inner]).max() > 3
    residual = s["blur_noise"].astype(np.float64) - s["blur"]
    assert 0.5 < residual.std() < 5 and abs(residual.mean()) < 0.5
    assert g["images/blur"].attrs["exposure_s"] == pytest.approx(0.0125)
    assert g["images/blur"].attrs["interpolation"] == "linear"
    assert g["images/blur_noise"].attrs["noise_sigma"] == pytest.approx(0.0125)
    assert [st["name"] for st in g.attrs["stages"]][-1] == "augment"


def test_one_regime_or_all_and_any_order_give_the_same_bytes(tmp_path):
    ref = make_store(tmp_path / "a.zarr", n_traj=2)
    augment(ref, AugmentConfig(seed=3), show_progress=False)
    other = make_store(tmp_path / "b.zarr", n_traj=2)
    for r in (Regime.BLUR_NOISE, Regime.NOMINAL, Regime.BLUR):
        augment(other, AugmentConfig(regimes=(r,), seed=3), show_progress=False)
    a, b = _streams(ref), _streams(other)
    assert a.keys() == b.keys() and len(a) == 2
    for key in a:
        assert a[key].keys() == b[key].keys() == {r.value for r in Regime}
        for name in a[key]:
            assert np.array_equal(a[key][name], b[key][name]), (key, name)
    # the noise differs between trajectories (seeded by the trajectory key) though the input is alike
    k0, k1 = sorted(a)
    assert not np.array_equal(a[k0]["blur_noise"] - a[k0]["blur"].astype(int),
                              a[k1]["blur_noise"] - a[k1]["blur"].astype(int))


@pytest.mark.slow
def test_same_bytes_with_one_or_two_workers(tmp_path):
    one = make_store(tmp_path / "one.zarr", n_traj=2)
    two = make_store(tmp_path / "two.zarr", n_traj=2)
    augment(one, AugmentConfig(), workers=1, show_progress=False)
    report = augment(two, AugmentConfig(), workers=2, show_progress=False)
    assert report.count("augmented") == 2
    a, b = _streams(one), _streams(two)
    for key in a:
        for name in a[key]:
            assert np.array_equal(a[key][name], b[key][name]), (key, name)


def test_rerun_skips_other_parameters_refused_unless_forced(tmp_path):
    url = make_store(tmp_path / "s.zarr")
    augment(url, AugmentConfig(), show_progress=False)
    before = _streams(url)
    assert augment(url, AugmentConfig(), show_progress=False).count("skipped") == 1
    with pytest.raises(UserError, match="already built with .*pass --force"):  # before any write
        augment(url, AugmentConfig(exposure_ms=5.0), show_progress=False)
    assert np.array_equal(_streams(url)["Env/Data_easy/P000"]["blur"], before["Env/Data_easy/P000"]["blur"])
    # nominal does not depend on the exposure: only blur and blur_noise are rebuilt
    report = augment(url, AugmentConfig(exposure_ms=5.0), force=True, show_progress=False)
    assert report.outcomes[0].built == ("blur", "blur_noise")
    g = store.open_store(url)["Env/Data_easy/P000"]
    assert g["images/blur"].attrs["exposure_s"] == pytest.approx(0.005)
    assert not np.array_equal(np.asarray(g["images/blur"][:]), before["Env/Data_easy/P000"]["blur"])


def test_interrupted_run_is_redone_with_the_same_bytes(tmp_path, monkeypatch):
    ref = make_store(tmp_path / "ref.zarr")
    augment(ref, AugmentConfig(), show_progress=False)
    url = make_store(tmp_path / "s.zarr")
    real_write, calls = store.write_frames, []

    def crashing_write(arr, start, data):
        calls.append(arr.path)
        if len(calls) == 4:  # second block, after the first block's three streams
            raise RuntimeError("simulated crash")
        real_write(arr, start, data)

    monkeypatch.setattr(store, "write_frames", crashing_write)
    with pytest.raises(RuntimeError, match="simulated crash"):
        augment(url, AugmentConfig(), show_progress=False)
    monkeypatch.setattr(store, "write_frames", real_write)
    g = store.open_store(url)["Env/Data_easy/P000"]
    assert not any(store.is_array_complete(g, r.array_path) for r in Regime)
    assert augment(url, AugmentConfig(), show_progress=False).count("augmented") == 1
    a, b = _streams(ref), _streams(url)
    for name in a["Env/Data_easy/P000"]:
        assert np.array_equal(a["Env/Data_easy/P000"][name], b["Env/Data_easy/P000"][name])


def test_memory_is_bounded_by_a_block_not_the_trajectory(tmp_path):
    import tracemalloc

    def peak_bytes(frames: int) -> int:
        url = make_store(tmp_path / f"m{frames}.zarr", frames=frames, h=96, w=128, chunk_frames=4)
        tracemalloc.start()
        augment(url, AugmentConfig(), show_progress=False)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return peak

    peak_bytes(4)  # imports and caches
    # 24 frames already fill the pipeline (a block read ahead, one computed, one being written);
    # what is in flight at the peak varies by up to about a block with the threads' timing
    short, long = peak_bytes(24), peak_bytes(96)
    whole = 96 * 96 * 128 * (3 + 8 + 1 + 3)  # rgb + flow + mask + three streams of the long one
    assert long - short < whole / 8 and long < whole / 4, (short, long)


def test_each_flow_chunk_is_read_once(tmp_path, monkeypatch):
    # Blocks are the rgb chunks and frame i needs flow i-1: the previous block's last flow is
    # handed on rather than its chunk decoded again. Every flow frame is read exactly once, and
    # the streams are those of blocks reading their flows afresh (one block: the whole trajectory).
    url = make_store(tmp_path / "s.zarr", frames=11, chunk_frames=4)
    reads = []
    read_frames = store.read_frames

    def recording(arr, start=0, stop=None):
        if arr.path.endswith("flow_px"):
            reads.append((start, stop))
        return read_frames(arr, start, stop)

    monkeypatch.setattr(store, "read_frames", recording)
    augment(url, AugmentConfig(), show_progress=False)
    frames = [j for a, b in reads for j in range(a, b)]
    assert sorted(frames) == list(range(10)) and len(reads) == 3, reads
    monkeypatch.setattr(store, "read_frames", read_frames)
    whole = make_store(tmp_path / "one.zarr", frames=11, chunk_frames=16)
    augment(whole, AugmentConfig(), show_progress=False)
    blocks, one = _streams(url), _streams(whole)
    assert blocks.keys() == one.keys()
    for key in blocks:
        assert blocks[key].keys() == one[key].keys() == {r.value for r in Regime}
        for regime, frames_ in blocks[key].items():
            np.testing.assert_array_equal(frames_, one[key][regime], err_msg=regime)


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vo_data.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.slow
def test_sigkill_part_way_then_rerun_gives_the_same_bytes(tmp_path):
    kw = dict(frames=40, h=128, w=160, chunk_frames=4)
    ref = make_store(tmp_path / "ref.zarr", **kw)
    augment(ref, AugmentConfig(), show_progress=False)
    for attempt in range(3):
        url = make_store(tmp_path / f"s{attempt}.zarr", **kw)
        chunks = Path(url) / "Env" / "Data_easy" / "P000" / "images" / "nominal" / "c"
        proc = _cli("augment", url)
        sigkill_when(proc, chunks.exists, timeout_s=60, poll_s=0.005)
        g = store.open_store(url)["Env/Data_easy/P000"]
        if not all(store.is_array_complete(g, r.array_path) for r in Regime):
            break
    else:
        pytest.fail("the run always finished before it could be killed")
    proc = _cli("augment", url)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "1 augmented" in out
    a, b = _streams(ref), _streams(url)
    for name in a["Env/Data_easy/P000"]:
        assert np.array_equal(a["Env/Data_easy/P000"][name], b["Env/Data_easy/P000"][name])


@pytest.mark.parametrize("args, needle", [
    (["--exposure-ms", "-1"], "exposure_ms"),
    (["--regime", "fog"], "--regime"),
    (["--noise-sigma", "-0.01"], "noise_sigma"),
    (["--gamma", "0"], "gamma"),
])
def test_bad_options_give_one_line_and_exit_2(tmp_path, args, needle):
    url = make_store(tmp_path / "s.zarr", frames=3)
    proc = _cli("augment", url, *args)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vo-data: error:") and needle in lines[0], err
    assert not any("images" in n for n in os.listdir(Path(url) / "Env" / "Data_easy" / "P000"))


def test_clashing_parameters_exit_2_from_the_cli(tmp_path):
    url = make_store(tmp_path / "s.zarr", frames=3)
    assert _cli("augment", url, "--regime", "blur").wait(timeout=60) == 0
    proc = _cli("augment", url, "--regime", "blur", "--exposure-ms", "1")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "--force" in err


def test_augment_frames_uses_flows_on_both_sides():
    # Pure block function, exposure x rate = 1: frame 0 has only its forward flow (8 px), frame 1
    # averages backward 8 px and forward 0 px (4 px), the last frame has only a zero backward flow.
    h, w = 8, 40
    rgb = np.zeros((3, h, w, 3), np.uint8)
    rgb[:, :, 20:] = 200
    flows = np.zeros((2, h, w, 2), np.float32)
    flows[0, ..., 0] = 8.0
    cfg = AugmentConfig(regimes=(Regime.BLUR, Regime.NOMINAL), exposure_ms=100.0, interpolation="linear")
    # each frame's motion from its own flows, whether computed in turn or one frame ahead in a thread
    with ThreadPoolExecutor(max_workers=1) as pool:
        for motion_pool in (None, pool):
            out = aug.augment_frames(rgb, flows, np.zeros((2, h, w), np.uint8), 0, range(3), 3, 10.0, "k",
                                     cfg, motion_pool)

            def ramp(frame):
                row = out[Regime.BLUR][frame, 4].astype(int)
                inner = np.nonzero((row != row[0]) & (row != row[-1]))[0]
                return (int(inner.min()), int(inner.max())) if inner.size else None

            # the edge between columns 19 and 20, spread over d px: columns within 19.5 +- (d/2 + 1/2)
            assert ramp(0) == (16, 23)
            assert ramp(1) == (18, 21)
            assert ramp(2) is None and np.array_equal(out[Regime.BLUR][2], out[Regime.NOMINAL][2])


def _sub_frame_psnr(tmp_path, exposures_ms, frames, size=96, interpolation="cubic"):
    """PSNR (dB) of the blur and nominal streams against renders averaged across the exposure."""
    from vo_data.blur import from_linear, to_linear
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.fixture import fixture
    from vo_data.synth.writer import SynthConfig, write_synth

    write_synth(tmp_path / "raw", SynthConfig(env="Fixture", trajectories=1, frames=max(frames) + 2,
                                              size=size, rate_hz=RATE_HZ, seed=0), progress=False)
    scene = fixture(0, "Fixture", 0, size)

    def psnr(a, b):
        return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b) ** 2))

    out = {}
    for exposure_ms in exposures_ms:
        url = str(tmp_path / f"s{exposure_ms}.zarr")
        convert(tmp_path / "raw", url, ConvertConfig(rate_hz=RATE_HZ), show_progress=False)
        augment(url, AugmentConfig(regimes=(Regime.NOMINAL, Regime.BLUR), exposure_ms=exposure_ms,
                                   interpolation=interpolation), show_progress=False)
        g = store.open_store(url)["Fixture/Data_easy/P000"]
        blur, nominal = np.asarray(g["images/blur"][:]), np.asarray(g["images/nominal"][:])
        stamps = np.asarray(g["stamp_s"][:])
        # sub-frames about 0.2 px of motion apart (the fixture moves < 0.07 px per ms at 96 px),
        # trapezoidal weights, averaged in linear intensity per channel, then gray
        n = int(exposure_ms / 3) + 5
        weights = np.ones(n)
        weights[[0, -1]] = 0.5
        weights /= weights.sum()
        rows = []
        for i in frames:
            times = stamps[i] + (np.arange(n) / (n - 1) - 0.5) * exposure_ms / 1e3
            linear = sum(w * to_linear(scene.render_at(t)[0], 2.2) for w, t in zip(weights, times))
            ref = cv2.cvtColor(from_linear(linear.astype(np.float32), 2.2), cv2.COLOR_RGB2GRAY)
            rows.append((psnr(blur[i], ref), psnr(nominal[i], ref)))
        out[exposure_ms] = np.array(rows)
    return out


@pytest.mark.slow
def test_flow_blur_matches_a_sub_frame_rendered_reference(tmp_path):
    """Fixture scene -> synth -> convert -> augment (cubic taps); the reference averages renders
    across the exposure. At 100 ms the blur is several px and the flow-based blur must be much
    closer to the reference than the sharp frame; at 12.5 ms (sub-pixel motion at 96 px) it must
    not be noticeably worse. Measured values are in docs/augment.md ("Interpolation of the taps")."""
    psnr = _sub_frame_psnr(tmp_path, (12.5, 100.0), frames=(1, 3))
    blur, nominal = psnr[100.0][:, 0], psnr[100.0][:, 1]
    assert blur.min() >= 40.0 and (blur - nominal).min() >= 2.0, psnr[100.0]
    blur, nominal = psnr[12.5][:, 0], psnr[12.5][:, 1]
    assert blur.min() >= 45.0 and (blur - nominal).min() >= -1.5, psnr[12.5]


@pytest.mark.slow
def test_default_bilinear_grey_blur_at_50_ms_is_within_39_db_of_the_reference(tmp_path):
    """The stage's defaults (bilinear taps on the grey frame) at a 50 ms exposure: at least 39 dB
    against renders averaged across the exposure. At 320 px (motion up to ~7 px) the blur is also
    much closer to them than the sharp frame; at 96 px (~2 px) bilinear look-ups low-pass the
    frame about as much as the motion does, so there it only has to clear 39 dB (measured values
    in docs/augment.md)."""
    psnr = _sub_frame_psnr(tmp_path / "96", (50.0,), frames=(1, 3, 5), interpolation="linear")[50.0]
    assert psnr[:, 0].min() >= 39.0, psnr
    psnr = _sub_frame_psnr(tmp_path / "320", (50.0,), frames=(1, 3), size=320, interpolation="linear")[50.0]
    assert psnr[:, 0].min() >= 39.0 and (psnr[:, 0] - psnr[:, 1]).min() >= 3.0, psnr

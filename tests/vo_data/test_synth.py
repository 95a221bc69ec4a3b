"""Fixture scenes: ray-cast geometry against an independent sphere tracer, stored flow against
reprojection, occlusion codes against an independent visibility test, determinism, atomic writes."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vo_data import tartanair as ta
from vo_data.errors import UserError
from vo_data.geometry import FlowMask, ned_body_to_opencv, project, unproject
from vo_data.synth import fixture
from vo_data.synth.fixture import BOX_CLEARANCE_M, EASY, HARD
from vo_data.synth.writer import SynthConfig, write_synth

SEED, ENV = 3, "TestEnv"


# ----------------------------------------------------------------------------- independent geometry
def _box_sdf(scene, p):
    """(N,B) exact Euclidean signed distances of points to every box (negative inside)."""
    out = []
    for b in scene.boxes:
        q = np.abs((p - np.asarray(b.center)) @ b.rotation()) - np.asarray(b.half)
        out.append(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))
    return np.stack(out, axis=1) if out else np.full((len(p), 0), np.inf)


def _free_distance(scene, p):
    """Distance from points in free space to the nearest surface (room walls or a box)."""
    room = np.minimum(p - np.asarray(scene.room_min), np.asarray(scene.room_max) - p).min(axis=1)
    return np.minimum(room, _box_sdf(scene, p).min(axis=1, initial=np.inf))


def _sphere_trace(scene, origin, dirs, t_max=None, eps=1e-7, steps=3000):
    """Independent ray caster: sphere tracing on the exact scene distance field.

    Returns (t (N,) along unit ``dirs``, converged (N,) bool). With t_max, stops there (no hit).
    """
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    t = np.zeros(len(dirs))
    done = np.zeros(len(dirs), bool)
    limit = np.full(len(dirs), np.inf) if t_max is None else t_max
    active = np.arange(len(dirs))
    for _ in range(steps):
        if active.size == 0:
            break
        d = _free_distance(scene, origin + t[active, None] * dirs[active])
        t[active] += d
        hit = (d < eps) | (t[active] >= limit[active])
        done[active[hit]] = True
        active = active[~hit]
    return np.minimum(t, limit), done


@pytest.fixture(scope="module", params=[EASY, HARD])
def fx(request):
    """Trajectory 0 at 64 px, easy and hard: both must satisfy every geometric invariant."""
    return fixture(SEED, ENV, 0, 64, request.param)


def test_depth_matches_independent_sphere_tracer(fx):
    for t_s in (0.0, 3.7, 9.1):
        T = fx.pose_at(t_s)
        rgb, depth = fx.render(T)
        assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8 and depth.dtype == np.float32
        v, u = np.mgrid[0:64, 0:64]
        rays_cam = np.stack([(u - fx.K[0, 2]) / fx.K[0, 0], (v - fx.K[1, 2]) / fx.K[1, 1],
                             np.ones_like(u, float)], -1).reshape(-1, 3)
        dirs = rays_cam @ T[:3, :3].T
        dist, ok = _sphere_trace(fx.scene, T[:3, 3], dirs)
        z_ref = dist / np.linalg.norm(rays_cam, axis=1)  # ray length -> z-depth
        assert ok.mean() > 0.995
        err = np.abs(z_ref - depth.ravel())[ok]
        assert (err < 1e-4 * np.maximum(z_ref[ok], 1)).mean() > 0.995, np.percentile(err, 99)


def test_unprojected_depth_lies_on_scene_surfaces_with_nothing_in_between(fx):
    T = fx.pose_at(5.0)
    _, depth = fx.render(T)
    X_cam = unproject(depth, fx.K).reshape(-1, 3)
    X = X_cam @ T[:3, :3].T + T[:3, 3]
    # on a surface: the exact distance field vanishes there (and the point is not inside a box)
    room = np.minimum(X - np.asarray(fx.scene.room_min), np.asarray(fx.scene.room_max) - X).min(axis=1)
    box = _box_sdf(fx.scene, X)
    on_surface = np.minimum(np.abs(room), np.abs(box).min(axis=1))
    assert on_surface.max() < 1e-4 * depth.max()
    assert room.min() > -1e-4 and box.min() > -1e-4
    # nothing occludes it: no point of the segment camera -> X lies inside a box
    for frac in np.linspace(0.02, 0.98, 25):
        P = T[:3, 3] + frac * (X - T[:3, 3])
        assert _box_sdf(fx.scene, P).min() > -1e-9
    # and projecting the world points with K and T_world_cam lands on their own pixels
    uv, z = project((X - T[:3, 3]) @ T[:3, :3], fx.K)
    v, u = np.mgrid[0:64, 0:64]
    np.testing.assert_allclose(uv[:, 0], u.ravel(), atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], v.ravel(), atol=1e-6)
    np.testing.assert_allclose(z, depth.ravel(), rtol=1e-6)


def test_points_on_boxes_project_to_pixels_that_see_them(fx):
    # Sample points on box faces, project them, and compare the ray cast through the exact
    # projected sub-pixel position with an independent visibility test.
    from vo_data.synth.scene import cast_rays, pixel_rays

    rng = np.random.default_rng(0)
    T = fx.pose_at(2.0)
    pts = []
    for b in fx.scene.boxes:
        local = rng.uniform(-1, 1, size=(400, 3)) * np.asarray(b.half)
        axis = rng.integers(0, 3, size=400)
        local[np.arange(400), axis] = np.where(rng.uniform(size=400) < 0.5, -1, 1) * np.asarray(b.half)[axis]
        pts.append(local @ b.rotation().T + np.asarray(b.center))
    X = np.concatenate(pts)
    X = X[(X[:, 2] < fx.scene.room_max[2] - 1e-3) & (X[:, 2] > fx.scene.room_min[2] + 1e-3)]
    uv, z = project((X - T[:3, 3]) @ T[:3, :3], fx.K)
    inside = (z > 0.05) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 63.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 63.5)
    X, uv, z = X[inside], uv[inside], z[inside]
    hits = cast_rays(fx.scene, T[:3, 3], pixel_rays(fx.K, uv[:, 0], uv[:, 1]) @ T[:3, :3].T)
    seg = np.linalg.norm(X - T[:3, 3], axis=1)
    dist, ok = _sphere_trace(fx.scene, T[:3, 3], X - T[:3, 3], t_max=seg * (1 - 1e-4))
    visible = ok & (dist >= seg * (1 - 1e-4) - 1e-9)
    assert visible.sum() > 50 and (~visible).sum() > 10
    np.testing.assert_allclose(hits.t[visible], z[visible], rtol=1e-7)
    assert (hits.t[~visible & ok] < z[~visible & ok] * (1 - 1e-5)).all()


def test_trajectory_stays_clear_smooth_and_varied():
    for index in range(3):
        f = fixture(SEED, ENV, index, 64)
        ts = np.arange(0.0, 120.0, 0.05)
        T = f.pose_at(ts)
        p = T[:, :3, 3]
        lo, hi = np.asarray(f.scene.room_min), np.asarray(f.scene.room_max)
        assert (p > lo + 0.49).all() and (p < hi - 0.49).all()
        assert _box_sdf(f.scene, p).min() > BOX_CLEARANCE_M - 1e-6
        # rotations: orthonormal, right-handed, smooth (bounded rate), some fast stretches
        R = T[:, :3, :3]
        np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-12)
        dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
        angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)) / 0.05
        assert angle.max() < 3.0 and np.percentile(angle, 95) > 0.3
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.05
        assert speed.max() > 3 * speed.min() and speed.max() < 4.0
        # any time is valid, the same for any rate: t = 0.35 s is frame 7 at 20 Hz and at 10 Hz 3.5
        np.testing.assert_allclose(f.pose_at(7 / 20), f.pose_at(np.array([0.35]))[0], atol=1e-12)


def test_flow_speed_reaches_fast_stretches():
    # Median rigid flow per frame at 10 Hz, scaled to 640 px: slow and fast stretches.
    from vo_data.geometry import relative_pose, rigid_flow

    f = fixture(SEED, ENV, 1, 64)
    med = []
    for t in np.arange(0, 40, 1.0):
        T0, T1 = f.pose_at(t), f.pose_at(t + 0.1)
        _, d0 = f.render(T0)
        flow, mask = rigid_flow(d0, f.K, relative_pose(T0, T1))
        med.append(np.median(np.linalg.norm(flow, axis=-1)[mask == 0]) * 640 / 64)
    assert min(med) < 8 and max(med) > 20


def test_textures_do_not_alias():
    # (1) A view rendered at 4x the size and area-averaged down must look like the 1x view: the
    # mip-mapped prefilter removes what the coarse grid cannot represent (point sampling the
    # full-resolution photos instead gives about 8 grey levels here).
    diffs = []
    for index in range(2):
        f_small, f_big = fixture(SEED, ENV, index, 64), fixture(SEED, ENV, index, 256)
        for t in (1.0, 6.0):
            small = f_small.render_at(t)[0].astype(np.float32)
            big = cv2.resize(f_big.render_at(t)[0].astype(np.float32), (64, 64), interpolation=cv2.INTER_AREA)
            diffs.append(np.abs(small - big).mean())
    assert np.mean(diffs) < 4.0, diffs
    # (2) No temporal sparkle: under a slow, steady sideways motion every pixel's value changes
    # smoothly, so the second temporal difference stays at the 8-bit quantisation level (point
    # sampling gives about 4.6 grey levels).
    f = fixture(SEED, ENV, 0, 96)
    T = f.pose_at(1.0)
    frames = []
    for k in range(6):
        Tk = T.copy()
        Tk[:3, 3] += T[:3, :3] @ np.array([0.004 * k, 0.002 * k, 0.0])
        frames.append(f.render(Tk)[0].astype(np.float32))
    F = np.stack(frames)
    assert np.abs(F[2:] - 2 * F[1:-1] + F[:-2]).mean() < 1.2


# ----------------------------------------------------------------------------- written trajectories
@pytest.fixture(scope="module")
def raw_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    write_synth(root, SynthConfig(env=ENV, trajectories=2, frames=6, size=64, rate_hz=10.0, seed=SEED),
                progress=False)
    return root


def test_layout_is_tartanair(raw_root):
    traj = raw_root / ENV / "Data_easy" / "P000"
    assert sorted(p.name for p in (traj / "image_lcam_front").iterdir()) == [f"{i:06d}_lcam_front.png" for i in range(6)]
    assert sorted(p.name for p in (traj / "depth_lcam_front").iterdir()) == [
        f"{i:06d}_lcam_front_depth.png" for i in range(6)]
    assert sorted(p.name for p in (traj / "flow_lcam_front").iterdir()) == [
        f"{i:06d}_{i + 1:06d}_flow.png" for i in range(5)]
    assert len((traj / "pose_lcam_front.txt").read_text().splitlines()) == 6
    found = ta.discover_trajectories(raw_root)
    assert [t.key for t in found] == [f"{ENV}/Data_easy/P000", f"{ENV}/Data_easy/P001"]
    assert not any(p.name.startswith(".") for p in (raw_root / ENV / "Data_easy").iterdir())


def test_trajectory_folder_holds_exactly_what_a_download_holds(raw_root):
    for name in ("P000", "P001"):
        assert sorted(p.name for p in (raw_root / ENV / "Data_easy" / name).iterdir()) == [
            "depth_lcam_front", "flow_lcam_front", "image_lcam_front", "pose_lcam_front.txt"]
    assert sorted(p.name for p in raw_root.iterdir()) == [".vo-synth", ENV]
    assert sorted(p.name for p in (raw_root / ENV).iterdir()) == ["Data_easy"]
    # the parameters live outside, one record per trajectory
    records = raw_root / ".vo-synth" / ENV / "Data_easy"
    assert sorted(p.name for p in records.iterdir()) == ["P000.json", "P001.json"]
    rec = json.loads((records / "P001.json").read_text())
    assert {k: rec[k] for k in ("seed", "env", "index", "frames", "size", "rate_hz", "camera")} == {
        "seed": SEED, "env": ENV, "index": 1, "frames": 6, "size": 64, "rate_hz": 10.0, "camera": "lcam_front"}


def test_stored_poses_and_images_equal_the_fixture(raw_root):
    traj = ta.discover_trajectories(raw_root)[1]
    f = fixture(SEED, ENV, 1, 64)
    T_file = ned_body_to_opencv(ta.read_poses(traj.pose_path(), expected_frames=6))
    np.testing.assert_allclose(T_file, f.pose_at(np.arange(6) / 10.0), atol=1e-12)
    rgb, depth = f.render(f.pose_at(0.4))
    np.testing.assert_array_equal(ta.read_rgb(traj.rgb_paths()[4], (64, 64)), rgb)
    np.testing.assert_array_equal(ta.read_depth(traj.depth_paths()[4]), depth)


@pytest.fixture(scope="module")
def hard_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw_hard")
    write_synth(root, SynthConfig(env=ENV, trajectories=1, frames=6, size=64, rate_hz=10.0, seed=SEED,
                                  difficulty="hard"), progress=False)
    return root


@pytest.mark.parametrize("root_name, difficulty", [("raw_root", EASY), ("hard_root", HARD)])
def test_stored_flow_equals_reprojection_from_depth_and_pose(root_name, difficulty, request):
    traj = ta.discover_trajectories(request.getfixturevalue(root_name))[0]
    assert traj.difficulty == difficulty
    f = fixture(SEED, ENV, 0, 64, difficulty)
    T = ned_body_to_opencv(ta.read_poses(traj.pose_path()))
    K = f.K
    n_valid = n_occ = 0
    for i, fp in enumerate(traj.flow_paths()):
        flow, mask = ta.read_flow(fp, (64, 64))
        d0 = ta.read_depth(traj.depth_paths()[i])
        d1 = ta.read_depth(traj.depth_paths()[i + 1])
        # reprojection written out by hand: X_w = T0 (d K^-1 [u v 1]), x1 = K T1^-1 X_w
        v, u = np.mgrid[0:64, 0:64].astype(np.float64)
        Xc = np.stack([(u - K[0, 2]) / K[0, 0] * d0, (v - K[1, 2]) / K[1, 1] * d0, d0], -1)
        Xw = Xc @ T[i, :3, :3].T + T[i, :3, 3]
        X1 = (Xw - T[i + 1, :3, 3]) @ T[i + 1, :3, :3]
        u1 = K[0, 0] * X1[..., 0] / X1[..., 2] + K[0, 2]
        v1 = K[1, 1] * X1[..., 1] / X1[..., 2] + K[1, 2]
        in_view = (X1[..., 2] > 0) & (u1 >= -0.5) & (u1 < 63.5) & (v1 >= -0.5) & (v1 < 63.5)
        np.testing.assert_array_equal(mask == FlowMask.OUT_OF_VIEW, ~in_view)
        valid = mask == FlowMask.VALID
        assert np.abs(flow[..., 0] - (u1 - u))[valid].max() <= 1 / 128 + 1e-4
        assert np.abs(flow[..., 1] - (v1 - v))[valid].max() <= 1 / 128 + 1e-4
        # the stored occlusion codes are the ones tested against frame 1's depth below
        np.testing.assert_array_equal(mask, f.flow(T[i], T[i + 1], d0, d1)[1])
        n_valid += valid.sum()
        n_occ += (mask == FlowMask.OCCLUDED).sum()
    assert n_valid > 1000 and n_occ > 0


@pytest.mark.parametrize("difficulty", [EASY, HARD])
def test_occlusion_codes_agree_with_independent_visibility(difficulty):
    # Independent occlusion: is anything between camera 1 and the frame-0 point? (sphere tracing)
    f = fixture(SEED, ENV, 0, 96, difficulty)
    K = f.K
    agree = total = n_hidden = n_hidden_found = 0
    pairs = []
    for t in np.arange(0.0, 30.0, 1.5):  # big sideways baselines, so occluded regions are wide
        T0 = f.pose_at(t)
        for side in (-0.8, 0.8):
            T1 = T0.copy()
            T1[:3, 3] += T0[:3, :3] @ np.array([side, 0.0, 0.0])
            if _free_distance(f.scene, T1[None, :3, 3])[0] > 0.3:
                pairs.append((T0, T1))
    for T0, T1 in pairs[::6]:
        d0, d1 = f.render(T0)[1], f.render(T1)[1]
        _, mask = f.flow(T0, T1, d0, d1)
        Xw = (unproject(d0, K) @ T0[:3, :3].T + T0[:3, 3]).reshape(-1, 3)
        uv1, z1 = project((Xw - T1[:3, 3]) @ T1[:3, :3], K)
        sel = mask.ravel() != FlowMask.OUT_OF_VIEW
        seg = np.linalg.norm(Xw[sel] - T1[:3, 3], axis=1)
        dist, ok = _sphere_trace(f.scene, T1[:3, 3], Xw[sel] - T1[:3, 3], t_max=seg * 0.97)
        hidden = ok & (dist < seg * 0.97 - 1e-9)
        # judge only pixels landing away from frame 1's depth edges: the stored test samples
        # frame 1's depth at the nearest pixel, which is ambiguous right at an edge
        ui = np.clip(np.rint(uv1[sel, 0]), 0, 95).astype(int)
        vi = np.clip(np.rint(uv1[sel, 1]), 0, 95).astype(int)
        lo = cv2.erode(d1, np.ones((3, 3), np.uint8))
        hi = cv2.dilate(d1, np.ones((3, 3), np.uint8))
        judged = ok & ((hi / lo)[vi, ui] < 1.05)
        stored_occ = mask.ravel()[sel] == FlowMask.OCCLUDED
        agree += (stored_occ == hidden)[judged].sum()
        total += judged.sum()
        n_hidden += hidden[judged].sum()
        n_hidden_found += (hidden & stored_occ)[judged].sum()
    assert n_hidden >= 20 and n_hidden_found / n_hidden > 0.98, (n_hidden_found, n_hidden)
    assert agree / total > 0.995, (agree, total)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, raw_root):
    digest = _tree_digest

    again = tmp_path / "again"
    write_synth(again, SynthConfig(env=ENV, trajectories=2, frames=6, size=64, seed=SEED), progress=False)
    assert digest(again) == digest(raw_root)
    other = tmp_path / "other"
    write_synth(other, SynthConfig(env=ENV, trajectories=1, frames=6, size=64, seed=SEED + 1), progress=False)
    a = (raw_root / ENV / "Data_easy" / "P000" / "image_lcam_front" / "000000_lcam_front.png").read_bytes()
    b = (other / ENV / "Data_easy" / "P000" / "image_lcam_front" / "000000_lcam_front.png").read_bytes()
    assert a != b


def test_rate_only_changes_sampling_times(tmp_path, raw_root):
    root = tmp_path / "r20"
    write_synth(root, SynthConfig(env=ENV, trajectories=1, frames=5, size=64, rate_hz=20.0, seed=SEED),
                progress=False)
    fast = ta.discover_trajectories(root)[0]
    slow = ta.discover_trajectories(raw_root)[0]
    for k in range(3):  # frame 2k at 20 Hz is frame k at 10 Hz
        assert fast.rgb_paths()[2 * k].read_bytes() == slow.rgb_paths()[k].read_bytes()


def test_interrupted_run_leaves_no_complete_looking_trajectory_and_resumes(tmp_path, monkeypatch, raw_root):
    import vo_data.synth.writer as w

    calls = {"n": 0}
    real = w.write_trajectory

    def dying(fx, frames, rate_hz, folder, on_frame=None):
        calls["n"] += 1
        if calls["n"] == 2:  # die part way through the second trajectory
            real(fx, 3, rate_hz, folder, on_frame)
            raise KeyboardInterrupt
        real(fx, frames, rate_hz, folder, on_frame)

    monkeypatch.setattr(w, "write_trajectory", dying)
    root = tmp_path / "killed"
    cfg = SynthConfig(env=ENV, trajectories=2, frames=6, size=64, seed=SEED)
    with pytest.raises(KeyboardInterrupt):
        write_synth(root, cfg, progress=False)
    base = root / ENV / "Data_easy"
    assert (base / "P000").is_dir() and not (base / "P001").exists() and (base / ".P001.partial").is_dir()
    assert [t.key for t in ta.discover_trajectories(root)] == [f"{ENV}/Data_easy/P000"]
    monkeypatch.setattr(w, "write_trajectory", real)
    report = write_synth(root, cfg, progress=False)
    assert [p.name for p in report.skipped] == ["P000"] and [p.name for p in report.written] == ["P001"]
    assert not (base / ".P001.partial").exists()
    for rel in ("P001/image_lcam_front/000005_lcam_front.png", "P001/flow_lcam_front/000004_000005_flow.png",
                "P001/pose_lcam_front.txt"):
        assert (base / rel).read_bytes() == (raw_root / ENV / "Data_easy" / rel).read_bytes()


def test_refuses_to_overwrite_unless_asked(tmp_path):
    root = tmp_path / "o"
    write_synth(root, SynthConfig(env=ENV, trajectories=1, frames=3, size=32, seed=SEED), progress=False)
    with pytest.raises(UserError, match="P000.*other parameters.*--overwrite"):
        write_synth(root, SynthConfig(env=ENV, trajectories=1, frames=4, size=32, seed=SEED), progress=False)
    write_synth(root, SynthConfig(env=ENV, trajectories=1, frames=4, size=32, seed=SEED, overwrite=True),
                progress=False)
    assert ta.discover_trajectories(root)[0].frame_count() == 4
    foreign = tmp_path / "f" / ENV / "Data_easy" / "P000"
    foreign.mkdir(parents=True)
    with pytest.raises(UserError, match="not written by vo-data synth"):
        write_synth(tmp_path / "f", SynthConfig(env=ENV, trajectories=1, frames=3, size=32), progress=False)


def _die_at(monkeypatch, step: str) -> None:
    """Make one step of committing trajectory P000 raise KeyboardInterrupt (a kill at that point):
    ``move_aside`` (the existing folder -> .P000.old), ``record`` (replacing the record file) or
    ``commit`` (.P000.partial -> P000)."""
    real_rename, real_replace = Path.rename, os.replace

    def rename(self, target):
        aside, commit = self.name == "P000", self.name.endswith(".partial")
        if (step == "move_aside" and aside) or (step == "commit" and commit):
            raise KeyboardInterrupt
        return real_rename(self, target)

    def replace(src, dst):
        if step == "record" and str(dst).endswith("P000.json"):
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(Path, "rename", rename)
    monkeypatch.setattr(os, "replace", replace)


def test_killed_just_before_the_commit_leaves_no_trajectory(tmp_path, monkeypatch, raw_root):
    root = tmp_path / "k"
    cfg = SynthConfig(env=ENV, trajectories=1, frames=6, size=64, seed=SEED)
    with monkeypatch.context() as m:
        _die_at(m, "commit")
        with pytest.raises(KeyboardInterrupt):
            write_synth(root, cfg, progress=False)
    base = root / ENV / "Data_easy"
    assert not (base / "P000").exists() and (root / ".vo-synth" / ENV / "Data_easy" / "P000.json").is_file()
    with pytest.raises(UserError, match="no TartanAirV2 trajectories"):
        ta.discover_trajectories(root)
    report = write_synth(root, cfg, progress=False)  # no --overwrite needed: nothing is there
    assert [p.name for p in report.written] == ["P000"]
    assert sorted(p.name for p in base.iterdir()) == ["P000"]
    for rel in ("P000/image_lcam_front/000005_lcam_front.png", "P000/pose_lcam_front.txt"):
        assert (base / rel).read_bytes() == (raw_root / ENV / "Data_easy" / rel).read_bytes()


@pytest.mark.parametrize("step, folder_left", [("move_aside", True), ("record", False), ("commit", False)])
def test_killed_overwrite_never_pairs_a_folder_with_another_record(step, folder_left, tmp_path, monkeypatch):
    root = tmp_path / "o"
    old_cfg = SynthConfig(env=ENV, trajectories=1, frames=3, size=32, seed=SEED)
    new_cfg = SynthConfig(env=ENV, trajectories=1, frames=4, size=32, seed=SEED, overwrite=True)
    write_synth(root, old_cfg, progress=False)
    with monkeypatch.context() as m:
        _die_at(m, step)
        with pytest.raises(KeyboardInterrupt):
            write_synth(root, new_cfg, progress=False)
    traj = root / ENV / "Data_easy" / "P000"
    assert traj.exists() == folder_left
    if folder_left:  # still the 3-frame folder, still described by its own record: skipped as such
        record = json.loads((root / ".vo-synth" / ENV / "Data_easy" / "P000.json").read_text())
        assert record["frames"] == ta.discover_trajectories(root)[0].frame_count() == 3
        assert [p.name for p in write_synth(root, old_cfg, progress=False).skipped] == ["P000"]
    report = write_synth(root, new_cfg, progress=False)  # the same command again finishes the job
    assert [p.name for p in report.written] == ["P000"]
    assert ta.discover_trajectories(root)[0].frame_count() == 4
    assert sorted(p.name for p in (root / ENV / "Data_easy").iterdir()) == ["P000"]
    again = SynthConfig(**{**new_cfg.__dict__, "overwrite": False})
    assert [p.name for p in write_synth(root, again, progress=False).skipped] == ["P000"]


def test_folder_without_its_record_is_foreign(tmp_path):
    root = tmp_path / "r"
    cfg = SynthConfig(env=ENV, trajectories=1, frames=3, size=32, seed=SEED)
    write_synth(root, cfg, progress=False)
    (root / ".vo-synth" / ENV / "Data_easy" / "P000.json").unlink()
    with pytest.raises(UserError, match="P000.*not written by vo-data synth.*--overwrite"):
        write_synth(root, cfg, progress=False)
    report = write_synth(root, SynthConfig(**{**cfg.__dict__, "overwrite": True}), progress=False)
    assert [p.name for p in report.written] == ["P000"]
    assert [p.name for p in write_synth(root, cfg, progress=False).skipped] == ["P000"]


def test_record_inside_the_folder_from_an_older_version_is_moved_out(tmp_path):
    root = tmp_path / "legacy"
    cfg = SynthConfig(env=ENV, trajectories=1, frames=3, size=32, seed=SEED)
    write_synth(root, cfg, progress=False)
    records = root / ".vo-synth"
    traj = root / ENV / "Data_easy" / "P000"
    (traj / "synth.json").write_bytes((records / ENV / "Data_easy" / "P000.json").read_bytes())
    shutil.rmtree(records)
    before = {p.name: p.stat().st_mtime_ns for p in (traj / "image_lcam_front").iterdir()}
    assert [p.name for p in write_synth(root, cfg, progress=False).skipped] == ["P000"]
    assert sorted(p.name for p in traj.iterdir()) == [
        "depth_lcam_front", "flow_lcam_front", "image_lcam_front", "pose_lcam_front.txt"]
    assert json.loads((records / ENV / "Data_easy" / "P000.json").read_text())["frames"] == 3
    assert {p.name: p.stat().st_mtime_ns for p in (traj / "image_lcam_front").iterdir()} == before


@pytest.mark.parametrize("kw, word", [({"frames": 1}, "frames"), ({"size": 2}, "size"),
                                      ({"env": "a/b"}, "env"), ({"rate_hz": 0.0}, "rate_hz")])
def test_bad_config_values(kw, word):
    with pytest.raises(UserError, match=word):
        SynthConfig(**kw)


def test_cli_synth(tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "vo_data.cli", "synth", str(out), "--env", "Cli", "--trajectories", "1",
           "--frames", "3", "--size", "32", "--seed", "1", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "1 trajectories written" in r.stdout
    assert len(list((out / "Cli" / "Data_easy" / "P000" / "flow_lcam_front").iterdir())) == 2
    r = subprocess.run(cmd[:-3] + ["--frames", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "frames" in r.stderr


# --- every seed works ------------------------------------------------------------------------
# sha256 of repr(scene) + repr(trajectory params), first 16 hex digits, computed with the code
# before scene re-draws existed (commit 109e16b): seeds that never failed must give the same scene.
BEFORE_REDRAWS = {
    (0, "Fixture", 0): "d4932e132da140ca", (1, "Fixture", 1): "e77a2590fd46d1cf",
    (7, "HardCheck", 0): "f3c1c373459564c2", (3, "Test", 2): "fda56774be1a7adb",
    (42, "Train", 0): "c4d28b1041434526", (5, "Fixture", 3): "6c31cc5fc580f480",
}
# (seed, env) pairs whose first scene admits no trajectory loop (they raised RuntimeError before)
USED_TO_FAIL = [(2, "HardCheck"), (121, "Test")]
USED_TO_FAIL_SLOW = [(155, "Train"), (90817, "HardCheck")]


def _scene_hash(f) -> str:
    return hashlib.sha256((repr(f.scene) + repr(f.trajectory.params)).encode()).hexdigest()[:16]


def test_seeds_that_worked_give_the_scenes_they_gave_before_redraws():
    for (seed, env, index), want in BEFORE_REDRAWS.items():
        assert _scene_hash(fixture(seed, env, index, 16)) == want, (seed, env, index)


def _drawn(monkeypatch) -> list[int]:
    """Record the re-draw index of every scene build_scene is asked for."""
    import importlib

    fixture_mod = importlib.import_module("vo_data.synth.fixture")  # the module, not the function
    redraws, real_rng = [], fixture_mod.fixture_rng

    def recording_rng(seed, env, index, redraw=0):
        redraws.append(redraw)
        return real_rng(seed, env, index, redraw)

    monkeypatch.setattr(fixture_mod, "fixture_rng", recording_rng)
    return redraws


def _check_redrawn(monkeypatch, pairs):
    from vo_data.synth.trajectory import MAX_TURN_RAD_PER_M

    for seed, env in pairs:
        redraws = _drawn(monkeypatch)
        f = fixture(seed, env, 0, 16)
        assert redraws[0] == 0 and len(redraws) >= 2, (seed, env, redraws)  # the first scene failed
        assert redraws == list(range(len(redraws)))  # a bounded sequence 0, 1, 2, ...
        again = fixture(seed, env, 0, 16)  # deterministic
        assert _scene_hash(again) == _scene_hash(f)
        # the scene keeps the generator's contract: loop inside the room, turn rate bounded
        traj = f.trajectory
        pts = traj.loop_point(np.linspace(0, 2 * np.pi, 512))
        assert (pts > np.asarray(f.scene.room_min)).all() and (pts < np.asarray(f.scene.room_max)).all()
        s = np.linspace(0, traj.perimeter_m, 2048, endpoint=False)
        h = traj.heading_of_arc(s)
        turn = np.abs(np.angle(np.exp(1j * np.diff(h, append=h[:1]))))
        assert turn.max() / (s[1] - s[0]) <= MAX_TURN_RAD_PER_M


def test_seeds_that_used_to_fail_are_redrawn_deterministically(monkeypatch):
    _check_redrawn(monkeypatch, USED_TO_FAIL)


@pytest.mark.slow
def test_more_seeds_that_used_to_fail(monkeypatch):
    _check_redrawn(monkeypatch, USED_TO_FAIL_SLOW)


SWEEP_ENVS = ("Fixture", "HardCheck", "Test", "Train", "Office")


@pytest.mark.slow
def test_the_first_seeds_give_a_fixture_for_every_env():
    for seed in range(5):  # 25 (seed, env) pairs, the default suite's share of the sweep below
        for env in SWEEP_ENVS:
            f = fixture(seed, env, seed % 3, 16)
            assert f.trajectory.perimeter_m > 0


@pytest.mark.long
def test_every_seed_env_pair_gives_a_fixture():
    for seed in range(40):  # 200 (seed, env) pairs: about 2 of them need a re-draw
        for env in SWEEP_ENVS:
            f = fixture(seed, env, seed % 3, 16)
            assert f.trajectory.perimeter_m > 0


# --- hard scenes ---------------------------------------------------------------------------
# Hashes of easy fixtures (rendered rgb + depth at t = 0, 2.5, 7.3 s, 64 px) and of a written
# Data_easy folder (TestEnv, 2 trajectories x 6 frames, 64 px, seed 3), computed with the code
# before hard scenes existed (commit 24c3481, the parent of 1f69d15): Data_easy must stay
# identical. The folder's hash covers each PNG's decoded pixels (shape, dtype, values), not its
# file bytes: OpenCV 5 compresses the same pixels into other bytes than 4.x did, and the old
# code under OpenCV 5.1 gives this same hash (checked when the hash was renewed).
EASY_RENDERS_BEFORE_HARD = {(3, "TestEnv", 0): "da1a5dfcf4d79b24", (0, "Fixture", 1): "651c1fb3bbc7a95e",
                            (5, "DemoTrain", 2): "a2a195577e25bccc"}
EASY_TREE_BEFORE_HARD = "fa44b9d23ac8e63e"


def _tree_digest(root: Path, decode_png: bool = False) -> str:
    """SHA-256 over every file's relative path and bytes; with ``decode_png``, a PNG's decoded
    pixels instead of its bytes (the encoder's byte stream differs between OpenCV versions)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            if decode_png and p.suffix == ".png":
                a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                h.update(f"{a.shape}{a.dtype}".encode())
                h.update(a.tobytes())
            else:
                h.update(p.read_bytes())
    return h.hexdigest()


# The hashes were taken where numpy dispatches its float64 ufuncs (sin, cos, ...) to AVX2 code.
# Where it has AVX-512 kernels for them they differ in the last bit (a quaternion of a written
# pose moves by 1e-17), so there the test reruns itself with those kernels off.
_NUMPY_BEYOND_AVX2 = ("X86_V4", "AVX512_ICL", "AVX512_SPR")


def _numpy_dispatches_beyond_avx2() -> bool:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return any(__cpu_features__.get(t, False) for t in _NUMPY_BEYOND_AVX2 if t in __cpu_dispatch__)


def test_easy_fixtures_are_byte_identical_to_before_hard_scenes(tmp_path):
    if _numpy_dispatches_beyond_avx2():
        if os.environ.get("NPY_DISABLE_CPU_FEATURES"):
            pytest.fail("numpy still dispatches to AVX-512 kernels with NPY_DISABLE_CPU_FEATURES set")
        env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(_NUMPY_BEYOND_AVX2)}
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            f"{__file__}::test_easy_fixtures_are_byte_identical_to_before_hard_scenes"],
                           env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
        return
    for (seed, env, index), want in EASY_RENDERS_BEFORE_HARD.items():
        f = fixture(seed, env, index, 64)
        h = hashlib.sha256()
        for t in (0.0, 2.5, 7.3):
            rgb, depth = f.render_at(t)
            h.update(rgb.tobytes())
            h.update(depth.tobytes())
        assert h.hexdigest()[:16] == want, (seed, env, index)
    write_synth(tmp_path, SynthConfig(env="TestEnv", trajectories=2, frames=6, size=64, seed=3), progress=False)
    assert _tree_digest(tmp_path / "TestEnv" / "Data_easy", decode_png=True)[:16] == EASY_TREE_BEFORE_HARD
    # and the records keep their keys, so outputs of earlier runs are still skipped, not refused
    rec = json.loads((tmp_path / ".vo-synth" / "TestEnv" / "Data_easy" / "P000.json").read_text())
    assert sorted(rec) == ["camera", "env", "frames", "generator", "index", "rate_hz", "seed", "size",
                           "synth_version"]


def test_bursts_integral_value_and_peak_rate():
    from scipy.integrate import cumulative_trapezoid

    from vo_data.synth.trajectory import Bursts, random_bursts

    b = random_bursts(np.random.default_rng(0), 3, 12.0, (0.4, 1.0), (0.5, 1.0))
    assert all(s + d <= 12.0 + 1e-9 for s, d in zip(b.start_s, b.dur_s))  # every bump inside a period
    t = np.linspace(-13.0, 30.0, 430001)
    v = b.value(t)
    num = cumulative_trapezoid(v, t, initial=0.0) + b.integral(t[0])
    np.testing.assert_allclose(b.integral(t), num, atol=1e-8)
    # periodic, continuous (also across the wrap), zero outside the bumps
    np.testing.assert_allclose(b.value(t[:1000] + 12.0), v[:1000], atol=1e-12)
    assert np.abs(np.diff(v)).max() < 1e-3
    # peak slope of amp * sin(pi x)^4 over dur is (3 sqrt(3) / 4) * pi * amp / dur (about 4.08)
    one = Bursts(10.0, (2.0,), (0.8,), (0.6,))
    tt = np.linspace(0, 10, 200001)
    slope = np.abs(np.gradient(one.value(tt), tt)).max()
    assert slope == pytest.approx(3 * np.sqrt(3) / 4 * np.pi * 0.6 / 0.8, rel=1e-4)
    np.testing.assert_allclose(one.value(np.array([1.99, 2.81, 5.0])), 0.0, atol=1e-30)


def _angular_rate(f, ts):
    R = f.pose_at(ts)[:, :3, :3]
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    return np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)) / np.diff(ts)


def test_hard_trajectory_stays_clear_with_fast_stretches():
    from vo_data.synth.hard import HARD_BOX_CLEARANCE_M, HARD_CEILING_MARGIN_M, HARD_WALL_MARGIN_M

    ts = np.arange(0.0, 60.0, 0.05)
    rates = {EASY: [], HARD: []}
    speeds = []
    for index in range(4):
        for diff in (EASY, HARD):
            rates[diff].append(_angular_rate(fixture(SEED, ENV, index, 16, diff), ts))
        f = fixture(SEED, ENV, index, 16, HARD)
        T = f.pose_at(ts)
        p = T[:, :3, 3]
        lo, hi = np.asarray(f.scene.room_min), np.asarray(f.scene.room_max)
        assert (p[:, :2] > lo[:2] + HARD_WALL_MARGIN_M - 1e-6).all()
        assert (p[:, :2] < hi[:2] - HARD_WALL_MARGIN_M + 1e-6).all()
        assert (p[:, 2] > lo[2] + HARD_CEILING_MARGIN_M - 1e-6).all() and (p[:, 2] < hi[2]).all()
        assert _box_sdf(f.scene, p).min() > HARD_BOX_CLEARANCE_M - 1e-2
        R = T[:, :3, :3]
        np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        speeds.append(np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.05)
    easy, hard = np.concatenate(rates[EASY]), np.concatenate(rates[HARD])
    speed = np.concatenate(speeds)
    # fast stretches (several rad/s: TartanAirV2's hard drone motion), but not fast all the time
    assert np.percentile(hard, 95) > 2.0 and np.percentile(hard, 95) > 2.5 * np.percentile(easy, 95)
    assert np.median(hard) < 1.0 and hard.max() < 10.0
    assert np.percentile(speed, 95) > 2.0 and speed.max() < 8.0


def _flow_by_hand(f, t0, t1):
    """Median rigid-flow magnitude (px) from t0 to t1, reprojected from frame t0's depth by hand."""
    K = f.K
    T0, T1 = f.pose_at(t0), f.pose_at(t1)
    d0 = f.render(T0)[1].astype(np.float64)
    v, u = np.mgrid[0:f.height, 0:f.width].astype(np.float64)
    Xc = np.stack([(u - K[0, 2]) / K[0, 0] * d0, (v - K[1, 2]) / K[1, 1] * d0, d0], -1)
    X1 = (Xc @ T0[:3, :3].T + T0[:3, 3] - T1[:3, 3]) @ T1[:3, :3]
    ok = X1[..., 2] > 0.05
    u1 = K[0, 0] * X1[..., 0] / X1[..., 2] + K[0, 2]
    v1 = K[1, 1] * X1[..., 1] / X1[..., 2] + K[1, 2]
    return float(np.median(np.hypot(u1 - u, v1 - v)[ok]))


def test_hard_flow_has_a_heavy_tail_at_10hz():
    # per-frame median flow at 10 Hz, scaled to the paper's 640 px
    med = {EASY: [], HARD: []}
    for diff in (EASY, HARD):
        for index in range(3):
            f = fixture(SEED, ENV, index, 40, diff)
            med[diff] += [_flow_by_hand(f, t, t + 0.1) * 640 / 40 for t in np.arange(0.0, 12.0, 0.5)]
    easy, hard = np.array(med[EASY]), np.array(med[HARD])
    assert np.percentile(hard, 90) > 60 and np.percentile(hard, 90) > 2 * np.percentile(easy, 90)
    assert np.median(hard) < 40  # the typical frame stays trackable: the tail is the fastest stretches
    # and the tail shrinks with the rate: the same instants at 40 Hz move a quarter as far
    f = fixture(SEED, ENV, 0, 40, HARD)
    t_fast = max(np.arange(0.0, 12.0, 0.5), key=lambda t: _flow_by_hand(f, t, t + 0.1))
    assert _flow_by_hand(f, t_fast, t_fast + 0.025) < 0.4 * _flow_by_hand(f, t_fast, t_fast + 0.1)


def test_hard_surfaces_are_low_gradient_low_contrast_and_often_dim():
    stats = {}
    for diff in (EASY, HARD):
        lowg, local, mean = [], [], []
        for index in range(3):
            f = fixture(SEED, ENV, index, 96, diff)
            for t in np.arange(0.0, 12.0, 1.0):
                g = cv2.cvtColor(f.render_at(t)[0], cv2.COLOR_RGB2GRAY).astype(np.float32)
                gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8
                gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8
                lowg.append((np.hypot(gx, gy) < 1.0).mean())  # under one grey level per px
                m = cv2.blur(g, (5, 5))  # local contrast: the 5x5 standard deviation around each pixel
                local.append(np.median(np.sqrt(np.maximum(cv2.blur(g * g, (5, 5)) - m * m, 0))))
                mean.append(g.mean())
        stats[diff] = np.mean(lowg), np.median(local), (np.array(mean) < 50).mean()
    (lg_e, lc_e, dim_e), (lg_h, lc_h, dim_h) = stats[EASY], stats[HARD]
    assert lg_h > lg_e + 0.15, stats
    assert lc_h < 0.5 * lc_e, stats
    assert dim_h > 0.1 and dim_h > 2 * dim_e, stats  # measured: 14 % vs 6 % of frames below grey 50


def test_hard_scenes_spread_over_kinds_and_surface_classes():
    from vo_data.synth.textures import FLAT, LOW_CONTRAST, PATTERNS, PLAIN

    shapes, classes, n_boxes = set(), set(), []
    for index in range(16):
        f = fixture(11, "Kinds", index, 16, HARD)
        size = np.subtract(f.scene.room_max, f.scene.room_min)
        short, long_ = sorted(size[:2])
        shapes.add("corridor" if long_ > 3 * short else "hall" if size[2] >= 5.0 else "room")
        n_boxes.append(len(f.scene.boxes))
        for m in f.scene.materials:
            classes.add("textureless" if m.texture in FLAT + PLAIN else "low" if m.texture in LOW_CONTRAST
                        else "pattern" if m.texture in PATTERNS else "photo")
    assert shapes == {"corridor", "hall", "room"}, shapes
    assert classes == {"textureless", "low", "pattern", "photo"}
    assert min(n_boxes) <= 4 and max(n_boxes) >= 10


def test_hard_trajectories_written_as_data_hard_deterministically(tmp_path, hard_root, raw_root):
    base = hard_root / ENV / "Data_hard"
    assert [t.key for t in ta.discover_trajectories(hard_root)] == [f"{ENV}/Data_hard/P000"]
    assert sorted(p.name for p in (base / "P000").iterdir()) == [
        "depth_lcam_front", "flow_lcam_front", "image_lcam_front", "pose_lcam_front.txt"]
    rec = json.loads((hard_root / ".vo-synth" / ENV / "Data_hard" / "P000.json").read_text())
    assert rec["difficulty"] == "Data_hard" and rec["hard_version"] >= 1
    again = tmp_path / "again"
    write_synth(again, SynthConfig(env=ENV, trajectories=1, frames=6, size=64, seed=SEED, difficulty="Data_hard"),
                progress=False)
    assert _tree_digest(again) == _tree_digest(hard_root)  # same seed, same bytes
    a = (base / "P000" / "image_lcam_front" / "000000_lcam_front.png").read_bytes()
    b = (raw_root / ENV / "Data_easy" / "P000" / "image_lcam_front" / "000000_lcam_front.png").read_bytes()
    assert a != b  # another stream than the easy scene of the same seed
    traj = ta.discover_trajectories(hard_root)[0]
    f = fixture(SEED, ENV, 0, 64, HARD)
    np.testing.assert_array_equal(ta.read_rgb(traj.rgb_paths()[3], (64, 64)), f.render_at(0.3)[0])


def test_difficulty_values():
    assert SynthConfig(difficulty="hard").difficulty == "Data_hard"
    assert SynthConfig(difficulty="Data_easy").difficulty == "Data_easy"
    with pytest.raises(UserError, match="difficulty.*'medium'.*easy or hard"):
        SynthConfig(difficulty="medium")
    with pytest.raises(ValueError, match="difficulty"):
        fixture(0, ENV, 0, 16, "Data_medium")


def test_cli_synth_hard(tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "vo_data.cli", "synth", str(out), "--env", "Cli", "--trajectories", "1",
           "--frames", "3", "--size", "32", "--seed", "1", "--difficulty", "hard", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Cli/Data_hard" in r.stdout
    assert len(list((out / "Cli" / "Data_hard" / "P000" / "flow_lcam_front").iterdir())) == 2
    r = subprocess.run(cmd[:-2] + ["medium"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "difficulty" in r.stderr

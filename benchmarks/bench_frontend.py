"""Per-frame time of the numba KLT frontend against an OpenCV-only frontend on the same frames.

The OpenCV-only frontend is the same OpenVINS pipeline with the two counted kernels replaced by
OpenCV (``cv2.calcOpticalFlowPyrLK`` on images, which rebuilds both pyramids each call, and
``cv2.findFundamentalMat(FM_RANSAC)``): same equalisation, same grid FAST top-up, same
parameters. Both run over the same frames (a textured mosaic under smooth rotation, zoom and
translation); the figure is the ratio of median per-frame process CPU times (both single-threaded
by default, so CPU time is the work done and is robust to shared cores; the wall-clock ratio
is printed too), goal <= 1.5. A second
figure times just KLT and RANSAC of both on *identical* inputs (the points our frontend tracked
in each frame). A third fits the paper's runtime model to the measured CPU time per update
at random parameter settings and reports R^2 on held-out settings. Peak memory: tracemalloc
peak of one pass of each, and the process max RSS.

The runtime-model figure (issue 13): for each image size (``--model-sizes``), parameter setting
(``--model-params``) and scene, the measured process CPU time of every tracked update (the
fastest of ``--repeats`` passes) divided by the paper's Table II estimate for that update's own
counts (``runtime_model.step_runtime_ms``: n_klt, patch size, n_ransac, N_ransac; the default
coefficients, a C++ OpenVINS frontend on a Ryzen 9 9950X3D); the table gives the median and the
10-90 % range of that ratio over updates, goal <= 1.5 at 640 px. Scenes: the fixture box room
``vo-data synth`` writes (seed 1, DemoTest trajectory 0, the demo's test scene) at 20 Hz in the
three regimes, made by the augment stage's own ``augment_frames``, and the texture mosaic above.
Next to it, the OpenCV-only frontend's CPU time per update on the same frames against the same
estimates: what a compiled (C++) KLT and RANSAC get against Table II on the machine at hand, so
the machine's speed and the implementation's can be told apart. ``--store S --trajectory T``
replaces the scenes by the first ``--frames`` frames of T's regime streams in store S (at the
store's own size; e.g. the experiment's hard scenes, whose noisy frames give FAST tens of
thousands of candidates).

    .venv/bin/python benchmarks/bench_frontend.py [--frames 40] [--size 640] [--repeats 5]
        [--model-sizes 320,640] [--model-params 20:15:2,40:7:1,10:31:3] [--model-only]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
import tracemalloc

import cv2
import numpy as np
from skimage import data

from vo_rl.frontend import FrontendConfig, FrontendParams, KLTFrontend
from vo_rl.frontend.fast_grid import GridDetector
from vo_rl.frontend.ransac import ransac_fundamental

SECTIONS = ("equalise", "pyramid", "detect", "klt", "ransac", "total")


def make_frames(n: int, size: int) -> list[np.ndarray]:
    """Frames of a 2.2*size mosaic of skimage textures under smooth similarity motion."""
    tiles = [data.camera(), data.brick(), data.gravel(), data.grass(),
             cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY), data.moon(), data.coins()[:300, :300],
             cv2.cvtColor(data.coffee(), cv2.COLOR_RGB2GRAY)[:400, :400], data.text()[:170, :170]]
    big = int(2.2 * size)
    cell = big // 3
    mosaic = np.zeros((big, big), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, 3)
        mosaic[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = cv2.resize(t, (cell, cell))
    frames = []
    for t in range(n):
        s = t / max(n - 1, 1)
        ang = 6.0 * np.sin(2 * np.pi * s)
        zoom = 1.0 + 0.08 * np.sin(np.pi * s)
        m = cv2.getRotationMatrix2D((big / 2, big / 2), ang, zoom)
        m[:, 2] -= (big - size) / 2 + np.array([60 * np.sin(2 * np.pi * s), 40 * s * 2 - 40])
        frames.append(cv2.warpAffine(mosaic, m, (size, size), flags=cv2.INTER_LINEAR))
    return frames


class OpenCVFrontend:
    """The same OpenVINS pipeline with OpenCV's LK and RANSAC (no counters)."""

    def __init__(self, cfg: FrontendConfig, K: np.ndarray) -> None:
        self.cfg, self.K = cfg, K
        self.det = GridDetector(cfg)
        self.prev_eq = None
        self.pts = np.zeros((0, 2), np.float32)

    def update(self, gray: np.ndarray, p: FrontendParams) -> tuple[int, dict[str, float]]:
        cfg, K = self.cfg, self.K
        times = dict.fromkeys(SECTIONS, 0.0)
        t0 = time.perf_counter()
        eq = cv2.equalizeHist(gray)
        times["equalise"] = time.perf_counter() - t0
        h, w = gray.shape
        if len(self.pts) == 0:
            t = time.perf_counter()
            _, self.pts = self.det.top_up(eq, self.pts, p.fast_threshold)
            times["detect"] = time.perf_counter() - t
        else:
            t = time.perf_counter()
            keep, new = self.det.top_up(self.prev_eq, self.pts, p.fast_threshold)
            p0 = np.concatenate([self.pts[keep], new]).astype(np.float32)
            times["detect"] = time.perf_counter() - t
            t = time.perf_counter()
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.klt_max_iter, cfg.klt_eps)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev_eq, eq, p0, p0.copy(),
                                                 winSize=(p.patch_size, p.patch_size),
                                                 maxLevel=cfg.pyr_levels, criteria=crit,
                                                 flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            p1 = p1.reshape(-1, 2)
            times["klt"] = time.perf_counter() - t
            t = time.perf_counter()
            inl = np.ones(len(p0), bool)
            if len(p0) >= cfg.ransac_min_points:
                n0 = ((p0 - K[:2, 2]) / np.diag(K)[:2]).astype(np.float32)
                n1 = ((p1 - K[:2, 2]) / np.diag(K)[:2]).astype(np.float32)
                _, m = cv2.findFundamentalMat(n0, n1, cv2.FM_RANSAC,
                                              p.ransac_px / K[:2, :2].diagonal().max(),
                                              cfg.ransac_confidence)
                inl = m.ravel().astype(bool) if m is not None else np.zeros(len(p0), bool)
            times["ransac"] = time.perf_counter() - t
            inside = ((p1[:, 0] >= 0) & (p1[:, 1] >= 0)
                      & (p1[:, 0].astype(int) < w) & (p1[:, 1].astype(int) < h))
            self.pts = p1[st.ravel().astype(bool) & inl & inside]
        self.prev_eq = eq
        times["total"] = time.perf_counter() - t0
        return len(self.pts), times


def run_ours(frames, cfg, K, p):
    fe = KLTFrontend(cfg, K)
    rows, stats, inputs = [], [], []
    for f in frames:
        c = time.process_time()
        r = fe.update(f, p)
        rows.append(dict(r.timings_s, cpu=time.process_time() - c))
        stats.append((r.n_features, r.n_tracked, r.n_klt, r.n_ransac, r.N_ransac))
        inputs.append(r)
    return rows, stats, inputs


def run_cv(frames, cfg, K, p):
    fe = OpenCVFrontend(cfg, K)
    rows, n = [], []
    for f in frames:
        c = time.process_time()
        k, t = fe.update(f, p)
        rows.append(dict(t, cpu=time.process_time() - c))
        n.append(k)
    return rows, n


def same_input_kernels(frames, cfg, K, p, size):
    """KLT and RANSAC of both on the exact points our frontend handed to them (CPU time)."""
    from vo_rl.frontend.klt import track_klt
    from vo_rl.frontend.pyramid import build_pyramid, levels_for_window

    fe = KLTFrontend(cfg, K)
    eqs = [cv2.equalizeHist(f) for f in frames]
    pyrs = [build_pyramid(e, cfg.pyr_levels) for e in eqs]
    lvl = levels_for_window(size, size, p.patch_size, cfg.pyr_levels)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.klt_max_iter, cfg.klt_eps)
    t_mk = t_ck = t_mr = t_cr = 0.0
    agree = total = 0
    thr = p.ransac_px / max(K[0, 0], K[1, 1])
    for i, f in enumerate(frames):
        fe_pts_before = fe._pts.copy()
        r = fe.update(f, p)
        if i == 0 or r.n_features == 0:
            continue
        keep, new = fe._detector.top_up(eqs[i - 1], fe_pts_before, p.fast_threshold)
        p0 = np.concatenate([fe_pts_before[keep], new]).astype(np.float32)
        t = time.process_time()
        m1, st, _ = track_klt(pyrs[i - 1], pyrs[i], p0, None, p.patch_size, lvl)
        t_mk += time.process_time() - t
        t = time.process_time()
        c1, cst, _ = cv2.calcOpticalFlowPyrLK(eqs[i - 1], eqs[i], p0, p0.copy(),
                                              winSize=(p.patch_size,) * 2, maxLevel=cfg.pyr_levels,
                                              criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        t_ck += time.process_time() - t
        both = st & (cst.ravel() > 0)
        agree += int((np.linalg.norm(m1[both] - c1.reshape(-1, 2)[both], axis=1) < 0.05).sum())
        total += int(both.sum())
        n0 = ((p0 - K[:2, 2]) / np.diag(K)[:2]).astype(np.float32)
        n1 = ((m1 - K[:2, 2]) / np.diag(K)[:2]).astype(np.float32)
        if len(p0) >= cfg.ransac_min_points:
            t = time.process_time()
            ransac_fundamental(n0, n1, thr, cfg.ransac_confidence)
            t_mr += time.process_time() - t
            t = time.process_time()
            cv2.findFundamentalMat(n0, n1, cv2.FM_RANSAC, thr, cfg.ransac_confidence)
            t_cr += time.process_time() - t
    return t_mk, t_ck, t_mr, t_cr, agree / max(total, 1)


def runtime_model_fit(frames, cfg, K, settings: int, seed: int = 0) -> str:
    """Fit the paper's runtime model (Table II form) to CPU time per update at random settings.

    Each setting (patch size, FAST and RANSAC thresholds drawn from the action space) runs a
    fresh frontend over a random stretch of 15 frames; even settings fit, odd ones test.
    """
    from vo_rl.scoring import runtime_model as rm

    rng = np.random.default_rng(seed)
    rows = []
    for k in range(settings):
        p = FrontendParams(int(rng.integers(5, 60)), int(2 * rng.integers(1, 21) + 1),
                           float(3 * (rng.integers(0, 100) / 99) ** 2))
        start = int(rng.integers(0, max(len(frames) - 15, 1)))
        passes = []
        for _ in range(2):  # the faster of two passes per frame (shared cores)
            fe = KLTFrontend(cfg, K)
            out = []
            for f in frames[start:start + 15]:
                c = time.process_time()
                r = fe.update(f, p)
                out.append((r.detected_on_current, r.n_klt, r.n_ransac, r.N_ransac,
                            1e6 * (time.process_time() - c)))
            passes.append(out)
        for (first, nk, nr, Nr, t0), (_, _, _, _, t1) in zip(*passes):
            if not first:
                rows.append((k, nk, p.patch_size, nr, Nr, min(t0, t1)))
    a = np.array(rows, float)
    X = rm.design_matrix(a[:, 1], a[:, 2], a[:, 3], a[:, 4])
    train = a[:, 0] % 2 == 0
    fit, keep = rm.fit_trimmed(X[train], a[train, 5])
    pred = X[~train] @ np.array(fit.coefficients)
    rel = np.median(np.abs(pred - a[~train, 5]) / a[~train, 5])
    return (f"runtime model (Table II form, trimmed NNLS) fitted to CPU time of "
            f"{keep.sum()}/{train.sum()} "
            f"updates at {(settings + 1) // 2} settings: R^2 {fit.r2:.3f}; on {(~train).sum()} updates "
            f"at {settings // 2} held-out settings: R^2 {rm.r_squared(a[~train, 5], pred):.3f}, "
            f"median relative error {100 * rel:.0f} %")


def room_frames(n: int, size: int, rate_hz: float = 20.0, seed: int = 1,
                env: str = "DemoTest") -> tuple[dict[str, list[np.ndarray]], np.ndarray]:
    """n frames of fixture trajectory 0 at ``rate_hz``, per regime, and the camera matrix."""
    from vo_data.stages.augment import AugmentConfig, augment_frames
    from vo_data.synth import fixture

    fx = fixture(seed, env, 0, size=size)
    poses = [fx.pose_at(i / rate_hz) for i in range(n)]
    views = [fx.render(pose) for pose in poses]
    flows = [fx.flow(poses[i], poses[i + 1], views[i][1], views[i + 1][1]) for i in range(n - 1)]
    out = augment_frames(np.stack([v[0] for v in views]), np.stack([f[0] for f in flows]),
                         np.stack([f[1] for f in flows]), 0, range(n), n, rate_hz,
                         f"{env}/Data_easy/P000", AugmentConfig())
    return {r.value: list(a) for r, a in out.items()}, fx.K


def store_frames(store: str, trajectory: str, n: int) -> tuple[dict[str, list[np.ndarray]], np.ndarray]:
    """The first n frames of each regime stream of ``trajectory`` in a Zarr store, and its K."""
    import zarr

    from vo_rl.evaluation.track import intrinsics

    try:
        group = zarr.open_group(store, mode="r")[trajectory]
    except (KeyError, FileNotFoundError, ValueError) as e:
        sys.exit(f"{store}: no trajectory group {trajectory!r} ({e})")
    if "images" not in group:
        sys.exit(f"{store}/{trajectory}: no images/ streams (run vo-data augment first)")
    streams = {name: list(group["images"][name][:n]) for name in sorted(group["images"].array_keys())}
    return streams, intrinsics(group)


def model_ratios(frames, cfg, K, p, repeats: int) -> dict[str, float]:
    """Per tracked update: fastest-of-``repeats`` CPU time / Table II estimate for its counts."""
    from vo_rl.scoring import runtime_model as rm

    model_cfg = rm.RuntimeModelConfig()
    cpu = np.full(len(frames), np.inf)
    model = np.zeros(len(frames))
    tracked = np.zeros(len(frames), bool)
    n_klt = np.zeros(len(frames))
    for _ in range(repeats):
        fe = KLTFrontend(cfg, K)
        for i, f in enumerate(frames):
            c = time.process_time()
            r = fe.update(f, p)
            cpu[i] = min(cpu[i], time.process_time() - c)
            model[i] = rm.step_runtime_ms(model_cfg, r.n_klt, p.patch_size, r.n_ransac, r.N_ransac)
            tracked[i] = not r.detected_on_current
            n_klt[i] = r.n_klt
    # The same pipeline with OpenCV's C++ LK and RANSAC in place of ours, on the same frames,
    # against the same estimates (of our counts: its tracks differ slightly): what a compiled
    # implementation measures against Table II on this machine.
    cv_cpu = np.full(len(frames), np.inf)
    for _ in range(repeats):
        fe_cv = OpenCVFrontend(cfg, K)
        for i, f in enumerate(frames):
            c = time.process_time()
            fe_cv.update(f, p)
            cv_cpu[i] = min(cv_cpu[i], time.process_time() - c)
    ratio = 1e3 * cpu[tracked] / model[tracked]
    cv_ratio = 1e3 * cv_cpu[tracked] / model[tracked]
    return dict(cpu_ms=1e3 * float(np.median(cpu[tracked])), model_ms=float(np.median(model[tracked])),
                ratio=float(np.median(ratio)), p10=float(np.percentile(ratio, 10)),
                p90=float(np.percentile(ratio, 90)), n_klt=float(np.mean(n_klt[tracked])),
                updates=int(tracked.sum()), cv_ms=1e3 * float(np.median(cv_cpu[tracked])),
                cv_ratio=float(np.median(cv_ratio)))


def runtime_model_table(args, cfg: FrontendConfig) -> None:
    """Print the measured / modelled ratio by size, parameter setting and scene (see docstring)."""
    settings = []
    for item in args.model_params.split(","):
        ft, ps, rp = item.split(":")
        settings.append(FrontendParams(int(ft), int(ps), float(rp)))
    if args.store:
        streams, K_store = store_frames(args.store, args.trajectory, args.frames)
        size_store = streams[next(iter(streams))][0].shape[1]
        if size_store not in {int(v) for v in args.model_sizes.split(",")}:
            sys.exit(f"{args.store}/{args.trajectory}: frames are {size_store} px wide; pass "
                     f"--model-sizes {size_store}")
    print(f"measured CPU time / Table II runtime model, per tracked update "
          f"(fastest of {args.repeats} passes; median [10-90 %]); goal <= 1.5 at 640 px")
    print(f"{'size':>5s} {'scene':11s} {'fast:patch:rho':>14s} {'n_klt':>6s} {'cpu ms':>7s} "
          f"{'model ms':>8s} {'ratio':>6s} {'[10-90 %]':>11s} {'opencv ms':>9s} {'ratio':>6s}")
    for size in (int(v) for v in args.model_sizes.split(",")):
        if args.store:  # the store's own frames, at its own size (no resampling)
            if size != size_store:
                continue
            scenes, K = streams, K_store
        else:
            scenes, K = room_frames(args.frames, size)
            scenes["mosaic"] = make_frames(args.frames, size)
        f, c = size / 2, (size - 1) / 2
        for name, frames in scenes.items():
            k = K if name != "mosaic" else np.array([[f, 0, c], [0, f, c], [0, 0, 1]])
            model_ratios(frames[:3], cfg, k, settings[0], 1)  # numba compile / cache load
            for p in settings:
                r = model_ratios(frames, cfg, k, p, args.repeats)
                print(f"{size:5d} {name:11s} {p.fast_threshold:>5d}:{p.patch_size}:{p.ransac_px:<4g} "
                      f"{r['n_klt']:6.0f} {r['cpu_ms']:7.3f} {r['model_ms']:8.3f} {r['ratio']:6.2f} "
                      f"[{r['p10']:.2f}-{r['p90']:.2f}] {r['cv_ms']:9.3f} {r['cv_ratio']:6.2f}")
    print("opencv: the same pipeline with cv2.calcOpticalFlowPyrLK and cv2.findFundamentalMat (C++) on "
          "the same frames, against the same estimates: the ratio a compiled frontend gets on this machine")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", type=int, default=640)
    ap.add_argument("--repeats", type=int, default=5,
                    help="passes of each frontend; per frame the fastest pass counts")
    ap.add_argument("--fast-threshold", type=int, default=20)
    ap.add_argument("--patch-size", type=int, default=15)
    ap.add_argument("--ransac-px", type=float, default=2.0)
    ap.add_argument("--num-pts", type=int, default=200)
    ap.add_argument("--cv-threads", type=int, default=1,
                    help="cv2.setNumThreads for both (our kernels are single-threaded); 0 = OpenCV default")
    ap.add_argument("--fit-settings", type=int, default=16,
                    help="random parameter settings for the runtime-model R^2 (0: skip)")
    ap.add_argument("--model-sizes", default="320,640",
                    help="image sizes (px, comma-separated) of the measured / modelled table")
    ap.add_argument("--model-params", default="20:15:2,40:7:1,10:31:3",
                    help="fast_threshold:patch_size:ransac_px settings of that table")
    ap.add_argument("--model-only", action="store_true",
                    help="print only the measured / modelled table")
    ap.add_argument("--store", help="a Zarr store (vo-data convert + augment): the table's scenes are "
                    "--trajectory's regime streams instead of the fixture room and the mosaic")
    ap.add_argument("--trajectory", help="ENV/DIFFICULTY/TRAJ of --store, e.g. HardTrain00/Data_hard/P000")
    args = ap.parse_args()
    if bool(args.store) != bool(args.trajectory):
        ap.error("--store and --trajectory go together")
    if args.cv_threads > 0:
        cv2.setNumThreads(args.cv_threads)
    cfg = FrontendConfig(num_pts=args.num_pts)
    runtime_model_table(args, cfg)
    if args.model_only:
        print(f"process max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
        return
    frames = make_frames(args.frames, args.size)
    f, c = args.size / 2, (args.size - 1) / 2
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1]])
    p = FrontendParams(args.fast_threshold, args.patch_size, args.ransac_px)

    run_ours(frames[:3], cfg, K, p)  # numba compile / cache load
    run_cv(frames[:3], cfg, K, p)
    # Cores are shared: per frame and section keep the fastest of the repeats, then the median
    # over frames (robust to the process being descheduled).
    ours_runs, cv_runs = [], []
    for _ in range(args.repeats):
        rows, best_stats, _ = run_ours(frames, cfg, K, p)
        ours_runs.append(rows)
        rows_cv, best_ncv = run_cv(frames, cfg, K, p)
        cv_runs.append(rows_cv)

    def robust(runs):
        return {k: float(np.median([min(run[i][k] for run in runs) for i in range(1, len(frames))]))
                for k in SECTIONS + ("cpu",)}

    best_ours, best_cv = robust(ours_runs), robust(cv_runs)

    tracemalloc.start()
    run_ours(frames, cfg, K, p)
    peak_ours = tracemalloc.get_traced_memory()[1]
    tracemalloc.reset_peak()
    run_cv(frames, cfg, K, p)
    peak_cv = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    t_mk, t_ck, t_mr, t_cr, agree = same_input_kernels(frames, cfg, K, p, args.size)
    st = np.array(best_stats[1:], float)
    print(f"frames {args.frames} x {args.size}^2, params {p}, cv2 threads {cv2.getNumThreads()}")
    print(f"mean per tracked frame: n_features {st[:, 0].mean():.0f}, n_tracked {st[:, 1].mean():.0f} "
          f"(OpenCV-only: {np.mean(best_ncv[1:]):.0f}), n_klt {st[:, 2].mean():.0f} "
          f"({st[:, 2].sum() / st[:, 0].sum():.1f} per point), n_ransac {st[:, 3].mean():.1f}, "
          f"N_ransac {st[:, 4].mean():.0f}")
    print(f"{'section':10s} {'ours ms':>9s} {'opencv ms':>10s}")
    for k in SECTIONS:
        print(f"{k:10s} {best_ours[k] * 1e3:9.3f} {best_cv[k] * 1e3:10.3f}")
    print(f"{'cpu':10s} {best_ours['cpu'] * 1e3:9.3f} {best_cv['cpu'] * 1e3:10.3f}"
          "   (process CPU time per update)")
    print(f"RATIO per-frame CPU time (median) ours / OpenCV-only: {best_ours['cpu'] / best_cv['cpu']:.2f}  "
          f"(goal <= 1.5); wall-clock total: {best_ours['total'] / best_cv['total']:.2f}")
    print(f"same inputs: KLT ours/cv2 {t_mk / t_ck:.2f} (ours includes no pyramid; cv2 builds both), "
          f"RANSAC ours/cv2 {t_mr / max(t_cr, 1e-12):.2f}; KLT positions within 0.05 px: {agree * 100:.1f} %")
    if args.fit_settings >= 2:
        print(runtime_model_fit(frames, cfg, K, args.fit_settings))
    print(f"peak traced memory: ours {peak_ours / 2**20:.1f} MiB, OpenCV-only {peak_cv / 2**20:.1f} MiB; "
          f"process max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()

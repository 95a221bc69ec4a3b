"""Calibration of the hard fixture scenes against the paper's Table IV PSO rows.

Builds a few hard trajectories exactly as a user would (``vo-data synth --difficulty hard``,
``convert``, ``upsample`` to 20 and 40 Hz, ``augment`` nominal / blur / blur_noise), runs the
frontend at OpenVINS defaults (FAST 20, patch 15 px, RANSAC 2 px: ``vo-rl track``'s API) on every
rate, regime and trajectory, and prints ours against the paper per rate:

- EPE mean / median (over frames of the per-frame mean EPE, as ``vo-rl track`` summarises);
- frames with N_fts < 8 and < 20, over-budget frames at s = 1 and s = 3, all per 1000 frames (the
  paper's counts divided by its 5500 test frames per rate, see :data:`PAPER_FRAMES_PER_RATE`);
- the fastest stretches (the fastest fifth of each rate's frame pairs by ground-truth median flow):
  EPE there, and blur's effect there (blur minus nominal, same frames);
- a FAST-threshold sweep (nominal images, 10 and 20 Hz): N_fts < 8 frames as the threshold rises.

Every step is resumable: the stages skip complete work, the per-run records are cached as JSON
Lines under ``OUT/records``. Calibrated against the paper's statistics only, never a policy's
results. 640 px is slow on a shared 2-core machine: keep ``--frames`` small (40 at 10 Hz is 160 at
40 Hz) and quote the load (``uptime``) with the figures.

Usage: ``.venv/bin/python benchmarks/calibrate_hard.py [--out data/calibrate_hard] [--frames 40]``
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
REGIMES = ("nominal", "blur", "blur_noise")
#: The paper's Table IV PSO rows: (s, rate) -> EPE mean, EPE median, N<8, N<20, over budget.
PAPER_PSO = {
    (1, 10): (3.702, 0.765, 401, 621, 897), (1, 20): (1.037, 0.625, 5, 13, 249),
    (1, 40): (0.843, 0.521, 22, 102, 20),
    (3, 10): (4.554, 0.880, 0, 123, 1492), (3, 20): (1.022, 0.553, 17, 65, 1399),
    (3, 40): (0.881, 0.601, 0, 0, 5412),
}
#: The paper's test set is "5 sequences ... 5500 frames in total". Its runtime medians only fit its
#: over-budget counts if every rate has about that many frames (40 Hz, s = 3: median 5.9 ms > 3.33
#: ms needs more than half the frames over budget, and 5412 > N/2 gives N < 10824, so not 4 x
#: 5500), so counts are normalised by 5500 at every rate.
PAPER_FRAMES_PER_RATE = 5500
FAST_FRACTION = 0.2  # the fastest fifth of each rate's frame pairs are its "fastest stretches"


def sh(argv: list[str]) -> None:
    """Run one CLI step (the command a user would type), failing loudly."""
    print(f"$ {shlex.join(argv)}", flush=True)
    t0 = time.perf_counter()
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    rc = subprocess.call(argv, env=env, cwd=ROOT)
    if rc != 0:
        sys.exit(f"step failed (exit {rc}): {shlex.join(argv)}")
    print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)


def store_path(out: Path, rate: int, difficulty: str) -> Path:
    return out / f"{difficulty}_{rate}hz.zarr"


def build(args, difficulty: str) -> None:
    """synth -> convert -> upsample -> augment for one difficulty (each stage resumes)."""
    raw = args.out / f"raw_{difficulty}"
    sh(["vo-data", "synth", str(raw), "--env", args.env, "--difficulty", difficulty,
        "--trajectories", str(args.trajectories), "--frames", str(args.frames), "--size", str(args.size),
        "--rate-hz", "10", "--seed", str(args.seed), "--quiet"])
    s10 = store_path(args.out, 10, difficulty)
    sh(["vo-data", "convert", str(raw), str(s10), "--workers", str(args.workers)])
    for r in args.rates:
        if r != 10:
            sh(["vo-data", "upsample", str(s10), str(store_path(args.out, r, difficulty)), "--rate-hz",
                str(r), "--workers", str(args.workers)])
    for r in args.rates:
        sh(["vo-data", "augment", str(store_path(args.out, r, difficulty)), "--regime", "all", "--seed",
            str(args.seed), "--workers", str(args.workers)])


def track_job(job: tuple[str, str, str, int, str]) -> str:
    """Run the frontend at OpenVINS defaults (FAST threshold ``fast``) over one trajectory and
    regime; records to ``out`` (skipped when already there). Runs in a worker process."""
    store, key, regime, fast, out = job
    if Path(out).exists():
        return out
    from vo_data.regimes import Regime
    from vo_rl.evaluation.track import run_track
    from vo_rl.frontend.config import FrontendConfig, FrontendParams

    run_track(store, key, Regime(regime), FrontendParams(fast_threshold=fast, patch_size=15, ransac_px=2.0),
              FrontendConfig(), json_out=out, notice=lambda m: None, progress=False)
    return out


def flow_speed(store: str, key: str) -> np.ndarray:
    """(T,) ground-truth median flow magnitude (px) of the pair into each frame (NaN at frame 0)."""
    from vo_data import store as vstore
    from vo_data.geometry import FlowMask

    g = vstore.trajectory_group(vstore.open_store(store, "r"), key)
    flow, mask = g["flow_px"], g["flow_mask"]
    out = np.full(int(g["rgb"].shape[0]), np.nan)
    for t in range(flow.shape[0]):
        m = np.asarray(mask[t]) == FlowMask.VALID
        if m.any():
            out[t + 1] = float(np.median(np.linalg.norm(np.asarray(flow[t])[m], axis=-1)))
    return out


def load(path: str) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def stats(recs: list[dict]) -> dict:
    """Table IV statistics at OpenVINS defaults, counts per 1000 frames, both budgets."""
    from vo_rl.scoring.runtime_model import RuntimeModelConfig, overrun
    from vo_rl.scoring.reward import RewardConfig

    rm, rw = RuntimeModelConfig(), RewardConfig()
    epe = np.array([r["epe_px_mean"] for r in recs if r["epe_px_mean"] is not None])
    nf = np.array([r["n_features"] for r in recs])
    tau = np.array([r["runtime_model_ms"] for r in recs])
    over = {s: np.array([overrun(t, s, rm.beta0, rw.budget_ms) > 0 for t in tau]) for s in (1, 3)}
    per_k = 1000.0 / max(len(recs), 1)
    return {"frames": len(recs), "epe_mean": float(epe.mean()) if epe.size else None,
            "epe_median": float(np.median(epe)) if epe.size else None,
            "lt8": per_k * int((nf < 8).sum()), "lt20": per_k * int((nf < 20).sum()),
            "over1": per_k * int(over[1].sum()), "over3": per_k * int(over[3].sum()),
            "runtime_mean": float(tau.mean()), "runtime_median": float(np.median(tau))}


def fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def table(args, results: dict, difficulty: str) -> list[str]:
    """The calibration table as markdown lines."""
    k = 1000.0 / PAPER_FRAMES_PER_RATE
    lines = ["| rate | source | frames | EPE mean / median [px] | N_fts<8 /1000 | N_fts<20 /1000 | "
             "over budget s=1 /1000 | over budget s=3 /1000 | runtime mean / median [ms] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in args.rates:
        if (1, r) in PAPER_PSO:
            e, m, l8, l20, o1 = PAPER_PSO[(1, r)]
            o3 = PAPER_PSO[(3, r)][4]
            lines.append(f"| {r} Hz | paper PSO (s=1 row; over s=3 from the s=3 row) | 5500 | {e:.2f} / {m:.2f} | "
                         f"{l8 * k:.1f} | {l20 * k:.1f} | {o1 * k:.1f} | {o3 * k:.1f} | - |")
        st = results[(difficulty, r, "all")]
        lines.append(f"| {r} Hz | ours {difficulty}, OpenVINS defaults, 3 regimes | {st['frames']} | "
                     f"{fmt(st['epe_mean'])} / {fmt(st['epe_median'])} | {st['lt8']:.1f} | {st['lt20']:.1f} | "
                     f"{st['over1']:.1f} | {st['over3']:.1f} | {st['runtime_mean']:.2f} / "
                     f"{st['runtime_median']:.2f} |")
    return lines


def detail_tables(args, results: dict, fast_stats: dict, sweep: dict, difficulty: str) -> list[str]:
    lines = ["", f"Per regime ({difficulty}, OpenVINS defaults):", "",
             "| rate | regime | EPE mean / median | N_fts<8 /1000 | N_fts<20 /1000 | over s=1 /1000 | over s=3 /1000 |",
             "|---|---|---|---|---|---|---|"]
    for r in args.rates:
        for reg in REGIMES:
            st = results[(difficulty, r, reg)]
            lines.append(f"| {r} Hz | {reg} | {fmt(st['epe_mean'])} / {fmt(st['epe_median'])} | "
                         f"{st['lt8']:.1f} | {st['lt20']:.1f} | {st['over1']:.1f} | {st['over3']:.1f} |")
    lines += ["", f"Fastest stretches ({difficulty}; the fastest {FAST_FRACTION:.0%} of each rate's frame "
              "pairs by ground-truth median flow) against the rest, EPE mean [px]:", "",
              "| rate | flow median there [px/frame] | nominal fast / rest | blur fast / rest | "
              "blur_noise fast / rest | blur - nominal, fast frames |", "|---|---|---|---|---|---|"]
    for r in args.rates:
        f = fast_stats[(difficulty, r)]
        cells = " | ".join(f"{fmt(f[reg]['fast'])} / {fmt(f[reg]['rest'])}" for reg in REGIMES)
        d = None if None in (f["blur"]["fast"], f["nominal"]["fast"]) else f["blur"]["fast"] - f["nominal"]["fast"]
        lines.append(f"| {r} Hz | {fmt(f['flow_fast'], '.1f')} | {cells} | {fmt(d, '+.2f')} |")
    if sweep:
        lines += ["", f"FAST threshold sweep ({difficulty}, nominal images): frames with N_fts < 8 / < 20 "
                  "per 1000:", "", "| rate | " + " | ".join(f"FAST {t}" for t in args.fast_sweep) + " |",
                  "|---|" + "---|" * len(args.fast_sweep)]
        for r in args.sweep_rates:
            lines.append(f"| {r} Hz | " + " | ".join(
                f"{sweep[(difficulty, r, t)]['lt8']:.0f} / {sweep[(difficulty, r, t)]['lt20']:.0f}"
                for t in args.fast_sweep) + " |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "calibrate_hard")
    ap.add_argument("--env", default="CalHard")
    ap.add_argument("--seed", type=int, default=7, help="Seed of the scenes and the noise.")
    ap.add_argument("--trajectories", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40, help="Frames per trajectory at 10 Hz.")
    ap.add_argument("--size", type=int, default=640)
    ap.add_argument("--rates", type=int, nargs="+", default=[10, 20, 40])
    ap.add_argument("--fast-sweep", type=int, nargs="*", default=[20, 40, 60, 80],
                    help="FAST thresholds of the starvation sweep (nominal images); none to skip.")
    ap.add_argument("--sweep-rates", type=int, nargs="*", default=[10, 20])
    ap.add_argument("--easy", action="store_true", help="Also build and measure the easy scenes.")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    difficulties = ["hard"] + (["easy"] if args.easy else [])
    for d in difficulties:
        build(args, d)

    from vo_data import store as vstore
    from vo_data.pool import process_pool

    rec_dir = args.out / "records"
    rec_dir.mkdir(exist_ok=True)
    jobs, keys = [], {}
    for d in difficulties:
        for r in args.rates:
            st = str(store_path(args.out, r, d))
            keys[(d, r)] = vstore.list_trajectories(vstore.open_store(st, "r"))
            for key in keys[(d, r)]:
                tag = key.replace("/", "_")
                for reg in REGIMES:
                    jobs.append((st, key, reg, 20, str(rec_dir / f"{d}_{r}hz_{tag}_{reg}_fast20.jsonl")))
                if r in args.sweep_rates:
                    for t in args.fast_sweep:
                        if t != 20:
                            jobs.append((st, key, "nominal", t, str(rec_dir / f"{d}_{r}hz_{tag}_nominal_fast{t}.jsonl")))
    todo = [j for j in jobs if not Path(j[4]).exists()]
    print(f"frontend runs: {len(jobs)} ({len(todo)} to do, {args.workers} workers)", flush=True)
    t0 = time.perf_counter()
    with process_pool(args.workers) as pool:
        for i, out in enumerate(pool.map(track_job, todo), 1):
            print(f"  [{i}/{len(todo)}] {Path(out).name} ({time.perf_counter() - t0:.0f} s)", flush=True)

    results, fast_stats, sweep = {}, {}, {}
    for d in difficulties:
        for r in args.rates:
            st = str(store_path(args.out, r, d))
            by_reg = {}
            speed = {}
            for key in keys[(d, r)]:
                speed[key] = flow_speed(st, key)
            allspeed = np.concatenate([v[1:] for v in speed.values()])
            cut = np.nanquantile(allspeed, 1 - FAST_FRACTION)
            fast_stats[(d, r)] = {"flow_fast": float(np.nanmedian(allspeed[allspeed >= cut]))}
            for reg in REGIMES:
                recs = []
                for key in keys[(d, r)]:
                    for rec in load(str(rec_dir / f"{d}_{r}hz_{key.replace('/', '_')}_{reg}_fast20.jsonl")):
                        v = speed[key][rec["frame"]]
                        rec["fast"] = bool(np.isfinite(v) and v >= cut)
                        recs.append(rec)
                by_reg[reg] = recs
                results[(d, r, reg)] = stats(recs)
                e_fast = [x["epe_px_mean"] for x in recs if x["fast"] and x["epe_px_mean"] is not None]
                e_rest = [x["epe_px_mean"] for x in recs if not x["fast"] and x["epe_px_mean"] is not None]
                fast_stats[(d, r)][reg] = {"fast": float(np.mean(e_fast)) if e_fast else None,
                                           "rest": float(np.mean(e_rest)) if e_rest else None}
            results[(d, r, "all")] = stats([x for reg in REGIMES for x in by_reg[reg]])
            if r in args.sweep_rates:
                for t in args.fast_sweep:
                    recs = [x for key in keys[(d, r)] for x in load(
                        str(rec_dir / f"{d}_{r}hz_{key.replace('/', '_')}_nominal_fast{t}.jsonl"))]
                    sweep[(d, r, t)] = stats(recs)

    load_avg = os.getloadavg()
    head = [f"Command: `.venv/bin/python benchmarks/calibrate_hard.py --trajectories {args.trajectories} "
            f"--frames {args.frames} --size {args.size} --seed {args.seed}` ({args.trajectories} x "
            f"{args.frames} frames at 10 Hz, {args.frames / 10:g} s each; load {load_avg[0]:.1f} / "
            f"{load_avg[1]:.1f} / {load_avg[2]:.1f}; {time.perf_counter() - t_start:.0f} s).", ""]
    lines = head.copy()
    for d in difficulties:
        lines += [f"### {d}", ""] + table(args, results, d) + detail_tables(args, results, fast_stats, sweep, d) + [""]
    text = "\n".join(lines) + "\n"
    print("\n" + text)
    (args.out / "calibration.md").write_text(text)
    (args.out / "calibration.json").write_text(json.dumps(
        {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
         "load": load_avg, "results": {f"{d}/{r}/{reg}": v for (d, r, reg), v in results.items()},
         "fastest": {f"{d}/{r}": v for (d, r), v in fast_stats.items()},
         "sweep": {f"{d}/{r}/fast{t}": v for (d, r, t), v in sweep.items()}}, indent=1) + "\n")
    print(f"written: {args.out / 'calibration.md'}, {args.out / 'calibration.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

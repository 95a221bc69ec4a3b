"""Benchmark of ``vo-rl report`` and ``vo-rl probe`` at the experiment's size, against reading their inputs.

Inputs are built at the ``pipeline:`` size of configs/experiment.yaml: 6 PPO runs (40 rollouts
logged, 20 scalar tags, a 2.5 MB model.zip each, one shared encoder), an evaluation of 6 RL runs,
2 PSO results and OpenVINS defaults at 10/20/40 Hz and s = 1, 3 (90/180/360 updates per run and
rate: 3 test scenes of 30 frames at 10 Hz), and for the probe a store of 7 trajectories with
cached embeddings (30/59/117 frames at 10/20/40 Hz, three regimes).

Floors (the work no implementation can skip):

* report: parse every record (``json.loads`` per line), iterate every tensorboard event
  (tensorboard's ``EventFileLoader``), copy every policy byte (``shutil.copyfile``). The command adds
  the table, the figures (matplotlib) and the README.
* probe: read the cached embeddings (:func:`vo_rl.encoder.probe.load_embeddings`) and solve one
  ridge regression in closed form with numpy. The command adds the cross-validation over 13
  regularisation strengths and the outputs.

Prints each command's time, its floor, the ratio, and peak RSS.

    .venv/bin/python benchmarks/bench_report.py
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

RATES = {10.0: 90, 20.0: 180, 40.0: 360}   # updates per run on the test split
REGIMES = ("nominal", "blur", "blur_noise")
TAGS = [f"reward/{k}" for k in ("reward", "reward_nominal", "reward_blur", "reward_blur_noise", "r_track",
                                "r_cov", "r_comp", "Q", "N_eff", "coverage", "tau_hat_ms", "over_budget",
                                "n_tracked", "fast_threshold", "patch_size", "ransac_px")] + \
       ["train/loss", "train/approx_kl", "train/entropy_loss", "time/fps"]


def record(rng, frame, regime, rate, s, method, run):
    epe = float(rng.gamma(2.0, 0.8))
    return {"frame": frame, "n_features": int(rng.integers(0, 200)), "n_tracked": 0, "epe_px_mean": epe,
            "epe_px_median": epe, "coverage": float(rng.random()), "feature_age_mean": float(rng.uniform(1, 20)),
            "n_klt": 0, "n_ransac": 0, "N_ransac": 0, "runtime_model_ms": float(rng.uniform(1, 8)),
            "runtime_measured_ms": 10.0, "over_budget": bool(rng.random() < 0.3),
            "reward": float(rng.normal(1.8, 0.2)), "fast_threshold": int(rng.integers(10, 100)),
            "patch_size": int(rng.choice([11, 15, 21])), "ransac_px": float(rng.uniform(0.5, 3)),
            "r_track": 1.0, "r_cov": 1.0, "r_comp": 0.0, "Q": 0.5, "N_eff": 80.0, "S": 1.0, "F": 1.0,
            "n_valid": 50, "D_s": 0.0, "trajectory": f"HardTest0{frame % 3}/Data_hard/P000",
            "store": "store.zarr", "regime": regime, "rate_hz": rate, "s": s, "step": frame,
            "split_index": frame, "method": method, "run": run}


def build_report_inputs(root: Path, enc_dir: Path) -> tuple[list[Path], Path, list[Path]]:
    from torch.utils.tensorboard import SummaryWriter

    from vo_rl.evaluation.evaluate import record_path
    from vo_rl.evaluation.table import RunSummary, aggregate, summarize_run, write_tables
    from vo_rl.scoring.record import write_jsonl

    rng = np.random.default_rng(0)
    runs = []
    for s in (1, 3):
        for seed in range(3):
            run = root / "runs" / f"rl_s{s}_seed{seed}"
            (run / "tb" / "PPO_0").mkdir(parents=True)
            shutil.copytree(enc_dir, run / "encoder")
            (run / "model.zip").write_bytes(rng.bytes(2_565_404))
            (run / "config.yaml").write_text(yaml.safe_dump({"seed": seed, "n_envs": 2, "env": {"reward": {"s": s}},
                                                             "ppo": {"n_steps": 256, "batch_size": 128,
                                                                     "n_epochs": 10}}))
            (run / "final.json").write_text(json.dumps({"num_timesteps": 20480, "wall_s": 3600.0,
                                                        "transitions_per_s": 5.7}))
            enc_id = json.loads((enc_dir / "encoder.json").read_text())["encoder_id"]
            (run / "env.json").write_text(json.dumps({"encoder_dir": "encoder", "encoder_id": enc_id}))
            w = SummaryWriter(str(run / "tb" / "PPO_0"))
            for k in range(1, 41):
                for tag in TAGS:
                    w.add_scalar(tag, float(rng.normal()), global_step=512 * k)
            w.close()
            runs.append(run)
    ev = root / "results" / "evaluation"
    methods = [(f"RL", r.name, float(r.name[4])) for r in runs] + [("PSO", "pso_s1", 1.0), ("PSO", "pso_s3", 3.0)]
    summaries: list[RunSummary] = []
    for s in (1.0, 3.0):
        for rate, n in RATES.items():
            for method, run, trained in methods + [("openvins", "openvins", s)]:
                if trained != s:
                    continue
                recs = [record(rng, f, REGIMES[(f // 16) % 3], rate, s, method, run) for f in range(n)]
                write_jsonl(record_path(ev, run, s, rate), recs)
                summaries.append(summarize_run(recs, s=s, rate_hz=rate, method=method, run=run))
    write_tables(ev, summaries, aggregate(summaries))
    pso = []
    for s in (1, 3):
        p = root / "results" / f"pso_s{s}.yaml"
        p.write_text(yaml.safe_dump({"method": "PSO", "s": float(s), "budget": 40, "particles": 8, "n_frames": 2520,
                                     "params": {"fast_threshold": 40, "patch_size": 15, "ransac_px": 2.0},
                                     "reward": 1.8, "evaluations_unique": 38}))
        pso.append(p)
    return runs, ev, pso


def report_floor(runs: list[Path], ev: Path, scratch: Path) -> float:
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    t = time.perf_counter()
    for path in sorted((ev / "records").glob("*.jsonl")):
        with open(path) as fh:
            [json.loads(line) for line in fh]
    for run in runs:
        for f in (run / "tb").rglob("events.out.tfevents.*"):
            sum(1 for _ in EventFileLoader(str(f)).Load())
        for f in ("model.zip", "env.json", "config.yaml", "final.json"):
            shutil.copyfile(run / f, scratch / f"{run.name}_{f}")
    for f in ("encoder.pt", "encoder.json"):
        shutil.copyfile(runs[0] / "encoder" / f, scratch / f)
    return time.perf_counter() - t


def build_probe_store(root: Path, enc_dir: Path) -> tuple[list[str], Path]:
    from vo_data.stages.augment import AugmentConfig, augment
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth
    from vo_rl.encoder.embed import embed_store

    stores = []
    for rate, frames in ((10.0, 30), (20.0, 59), (40.0, 117)):
        d = root / f"probe{int(rate)}"
        for env, n in (("HardTrain", 4), ("HardTest", 3)):
            for i in range(n):
                write_synth(d / "raw", SynthConfig(env=f"{env}{i:02d}", trajectories=1, frames=frames, size=32,
                                                   rate_hz=rate, seed=i), progress=False)
        convert(d / "raw", d / "store.zarr", ConvertConfig(rate_hz=rate), show_progress=False)
        augment(d / "store.zarr", AugmentConfig(), show_progress=False)
        embed_store(d / "store.zarr", enc_dir, show_progress=False)
        stores.append(str(d / "store.zarr"))
    config = root / "probe.yaml"
    config.write_text(yaml.safe_dump({"train": {"splits": {"train": ["HardTrain*"], "test": ["HardTest*"]}}}))
    return stores, config


def probe_floor(stores: list[str], config: Path, enc_id: str) -> float:
    from vo_rl.encoder.probe import load_embeddings
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    t = time.perf_counter()
    tc = load_train_config(config)
    regimes = tc.env.loader.schedule.regimes
    train = load_embeddings(resolve_split(stores, tc.splits, "train", regimes, need_flow=False), enc_id, regimes)
    load_embeddings(resolve_split(stores, tc.splits, "test", regimes, need_flow=False), enc_id, regimes)
    x = (train.x - train.x.mean(0)) / (train.x.std(0) + 1e-12)
    y = np.eye(len(regimes))[train.y] * 2 - 1
    np.linalg.solve(x.T @ x + np.eye(x.shape[1]), x.T @ y)
    return time.perf_counter() - t


def main() -> int:
    import torch

    from vo_rl.encoder.model import ImageEncoder, save_encoder
    from vo_rl.encoder.probe import ProbeConfig, probe
    from vo_rl.evaluation.report import ReportConfig, report

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        torch.manual_seed(0)
        enc_id = save_encoder(ImageEncoder(), root / "encoder")
        runs, ev, pso = build_report_inputs(root, root / "encoder")
        n_recs = sum(1 for p in (ev / "records").glob("*.jsonl") for _ in open(p))
        cfg = ReportConfig(out=str(root / "results"), evaluation=str(ev), runs=tuple(map(str, runs)),
                           pso=tuple(map(str, pso)), command="python pipelines/experiment.py")
        scratch = root / "scratch"
        scratch.mkdir()
        floor_a = report_floor(runs, ev, scratch)
        t = time.perf_counter()
        report(cfg)
        cmd = time.perf_counter() - t
        floor_b = report_floor(runs, ev, scratch)
        t = time.perf_counter()
        report(cfg)
        rerun = time.perf_counter() - t
        floor = (floor_a + floor_b) / 2
        print(f"report: {cmd:.2f} s for 6 runs, {n_recs} records; floor (parse records, tb events, copy "
              f"policies) {floor:.2f} s; report / floor = {cmd / floor:.1f}; rerun {rerun:.2f} s")

        stores, config = build_probe_store(root, root / "encoder")
        floor_a = probe_floor(stores, config, enc_id)
        t = time.perf_counter()
        res = probe(ProbeConfig(data=tuple(stores), encoder=str(root / "encoder"), out=str(root / "probe"),
                                config=str(config)))
        cmd = time.perf_counter() - t
        floor = (floor_a + probe_floor(stores, config, enc_id)) / 2
        print(f"probe: {cmd:.2f} s for {res['n_train']} + {res['n_test']} embeddings; floor (read caches, one "
              f"closed-form ridge) {floor:.2f} s; probe / floor = {cmd / floor:.1f}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS: {rss:.0f} MiB; load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

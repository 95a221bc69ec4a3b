"""Frontend + VIO over one camera + IMU store sequence, scored against its ground truth.

:func:`run_vio` runs the KLT frontend (the dataset's OpenVINS preset, RANSAC on undistorted points)
with a method's parameters on every image, feeds its tracks to :class:`vo_rl.vio.estimator.Vio`,
and reports per run: ATE (translation RMSE after SE(3) Umeyama alignment over the span where
ground truth exists), the frontend runtime (measured wall time and the runtime model's), the
fraction of frames with fewer than 8 and 20 tracked features, and the VIO step time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from vo_data import store as vstore
from vo_data.datasets.camera import CameraModel
from vo_data.datasets.sequence import ImuNoise
from vo_data.errors import UserError
from vo_data.lock import check_output_dir, writer_lock
from vo_rl.baselines import presets
from vo_rl.evaluation.ate import AteResult, ate
from vo_rl.vio.estimator import Vio, VioConfig, VioResult

PRESET_DIR = presets.PRESET_DIR  # the packaged configs/frontend/
#: The OpenVINS frontend preset of each dataset (configs/frontend/<name>.yaml).
DATASET_PRESETS = {"euroc": "euroc", "tumvi": "tum_vi", "uzhfpv": "uzhfpv_indoor"}


@dataclass
class Sequence:
    """A camera + IMU store sequence, loaded for the VIO (images stay in the store)."""

    key: str
    dataset: str
    images: object
    stamp_ns: np.ndarray
    camera: CameraModel
    noise: ImuNoise
    imu_stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gt_stamp_ns: np.ndarray
    gt_T: np.ndarray
    gt_v: np.ndarray | None


def load_sequence(url: str, key: str) -> Sequence:
    """Open trajectory ``key`` of the store at ``url``; it must be a complete camera + IMU sequence."""
    g = vstore.trajectory_group(vstore.open_store(url), key)
    if not vstore.is_complete(g):
        raise UserError(f"{url}/{key}: incomplete; expected a finished `vo-data convert`")
    if not vstore.is_camera_imu(g):
        raise UserError(f"{url}/{key}: not a camera + IMU sequence (kind {g.attrs.get('kind')!r}); expected "
                        "one converted from EuRoC, TUM-VI or UZH-FPV")
    read = vstore.read_frames  # checked reads: a missing or corrupt chunk is one line
    gt_v = read(g["gt/v_world_m_s"]) if "gt/v_world_m_s" in g else None
    return Sequence(key, g.attrs["dataset"], g["images/nominal"], read(g["stamp_ns"]),
                    CameraModel.from_attrs(g.attrs["camera_model"]), ImuNoise.from_attrs(g.attrs["imu"]),
                    read(g["imu/stamp_ns"]), read(g["imu/gyro_rad_s"]), read(g["imu/accel_m_s2"]),
                    read(g["gt/stamp_ns"]), read(g["gt/T_world_body"]), gt_v)


@dataclass
class RunResult:
    """One run: the VIO's output and the figures."""

    vio: VioResult
    ate: AteResult
    frontend_ms_mean: float
    frontend_model_ms_mean: float
    frac_below_8: float
    frac_below_20: float
    vio_step_ms_mean: float
    frames: int


def run_once(seq: Sequence, params, vio_cfg: VioConfig = VioConfig(), frontend_config=None,
             progress: Callable[[int], None] | None = None, frames: int | None = None,
             runtime_cfg=None) -> RunResult:
    """Frontend with fixed ``params`` (``FrontendParams``) + VIO over the sequence."""
    from vo_rl.frontend import KLTFrontend, load_frontend_preset
    from vo_rl.scoring.runtime_model import RuntimeModelConfig, update_runtime_us

    if frontend_config is None:
        frontend_config, _ = load_frontend_preset(PRESET_DIR / f"{DATASET_PRESETS[seq.dataset]}.yaml")
    fe = KLTFrontend(frontend_config, seq.camera.K, seq.camera.undistort)
    vio = Vio(seq.camera, seq.noise, seq.imu_stamp_ns, seq.gyro, seq.accel, vio_cfg,
              (seq.gt_stamp_ns, seq.gt_T, seq.gt_v))
    n = len(seq.stamp_ns) if frames is None else min(frames, len(seq.stamp_ns))
    first = 0
    if vio_cfg.init == "gt":  # start at the first image inside the ground truth (after the pickup)
        on_imu_clock = seq.stamp_ns + int(round(seq.camera.time_offset_s * 1e9))
        first = int(np.searchsorted(on_imu_clock, seq.gt_stamp_ns[0]))
        if first >= n - 1:
            raise UserError(f"{seq.key}: ground truth starts after the last image used; expected --init rest")
    chunk = seq.images.chunks[0]
    # one untimed update on a throwaway frontend first: the measured runtime excludes numba's
    # compilation / cache loading of the first call in a process
    KLTFrontend(frontend_config, seq.camera.K, seq.camera.undistort).update(
        vstore.read_frames(seq.images, first, first + 1)[0], params)
    total_s, tracked, counters = [], [], []
    for start in range(first - first % chunk, n, chunk):
        block = vstore.read_frames(seq.images, start, min(start + chunk, n))
        for j, img in enumerate(block):
            if start + j < first:
                continue
            r = fe.update(img, params)
            total_s.append(r.timings_s["total"])
            tracked.append(r.n_tracked if not r.detected_on_current else r.n_features)
            counters.append((r.n_klt, params.patch_size, r.n_ransac, r.N_ransac))
            if len(total_s) == 2:  # the first pair of images: is the start static?
                flow = np.linalg.norm(r.pts - r.prev_pts, axis=1)
                vio.check_static(float(np.median(flow)) if len(flow) else 0.0)
            vio.add_frame(int(seq.stamp_ns[start + j]), r.ids, r.pts)
        if progress is not None:
            progress(len(block))
    res = vio.result()
    # ground truth only where it exists (it starts after the images: the pickup)
    inside = (res.stamp_ns >= seq.gt_stamp_ns[0]) & (res.stamp_ns <= seq.gt_stamp_ns[-1])
    a = ate(res.stamp_ns[inside], res.T_world_body[inside, :3, 3], seq.gt_stamp_ns, seq.gt_T[:, :3, 3],
            max_diff_ns=int(np.median(np.diff(seq.gt_stamp_ns))))
    c = np.asarray(counters, np.float64)
    model_us = update_runtime_us(runtime_cfg or RuntimeModelConfig(), c[:, 0], c[:, 1], c[:, 2], c[:, 3])
    tr = np.asarray(tracked)
    return RunResult(res, a, float(np.mean(total_s)) * 1e3, float(model_us.mean()) * 1e-3,
                     float((tr < 8).mean()), float((tr < 20).mean()),
                     float(res.step_s.mean()) * 1e3, n)


# ----------------------------------------------------------------------------- `vo-rl vio`
def resolve_params(spec: str, dataset: str):
    """(label, FrontendParams) of a ``--policy``: ``static:dataset`` (the sequence's OpenVINS
    preset), any ``static:NAME`` / PSO yaml that ``vo-rl evaluate`` accepts.

    Raises:
        UserError: an RL run directory (the policy is not yet run inside the VIO loop).
    """
    from vo_rl.evaluation.evaluate import parse_method

    if spec in ("static:dataset", "dataset"):
        spec = f"{DATASET_PRESETS[dataset]}=static:{DATASET_PRESETS[dataset]}"
    m = parse_method(spec)
    if m.kind == "rl":
        raise UserError(f"--policy {spec}: RL policies are not run inside the VIO yet; expected "
                        "static:NAME (e.g. static:dataset) or a `vo-rl pso` yaml")
    return m.run, m.params


def summarise(runs: list[RunResult]) -> dict:
    """Mean and median over runs of each figure (the paper's Table V columns)."""
    cols = {"ate_m": [r.ate.rmse_m for r in runs], "frontend_ms": [r.frontend_ms_mean for r in runs],
            "frontend_model_ms": [r.frontend_model_ms_mean for r in runs],
            "frac_nfts_below_8": [r.frac_below_8 for r in runs],
            "frac_nfts_below_20": [r.frac_below_20 for r in runs],
            "vio_step_ms": [r.vio_step_ms_mean for r in runs]}
    return {k: {"mean": float(np.mean(v)), "median": float(np.median(v))} for k, v in cols.items()}


def plot_trajectory(path: Path, seq: Sequence, run: RunResult, title: str) -> Path:
    """Top view (x-y) and height over time of the aligned estimate against the ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vo_data import atomic

    est = run.ate.alignment.apply(run.vio.T_world_body[:, :3, 3])
    gt = seq.gt_T[:, :3, 3]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    ax[0].plot(gt[:, 0], gt[:, 1], "k-", lw=1.5, label="ground truth")
    ax[0].plot(est[:, 0], est[:, 1], "C1-", lw=1, label=f"VIO (ATE {run.ate.rmse_m * 100:.1f} cm)")
    ax[0].set_xlabel("x [m]"), ax[0].set_ylabel("y [m]"), ax[0].axis("equal"), ax[0].legend()
    t0 = seq.gt_stamp_ns[0]
    ax[1].plot((seq.gt_stamp_ns - t0) * 1e-9, gt[:, 2], "k-", lw=1.5, label="ground truth")
    ax[1].plot((run.vio.stamp_ns - t0) * 1e-9, est[:, 2], "C1-", lw=1, label="VIO")
    ax[1].set_xlabel("t [s]"), ax[1].set_ylabel("z [m]"), ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def run_vio(url: str, key: str, policies: list[str], runs: int, vio_cfg: VioConfig, out: str | Path,
            frames: int | None = None, progress: bool = True) -> dict:
    """``vo-rl vio``: every method ``runs`` times; writes per method the first run's TUM trajectory
    (``<label>.tum``) and plot (``<label>.png``), and ``vio.json`` with every run and the summary."""
    if runs < 1:
        raise UserError(f"--runs {runs}: expected at least 1")
    check_output_dir(out, "--out")  # before any compute
    with writer_lock(out, "results directory"):  # one writer per output folder
        return _run_vio(url, key, policies, runs, vio_cfg, Path(out), frames, progress)


def _run_vio(url: str, key: str, policies: list[str], runs: int, vio_cfg: VioConfig, out: Path,
             frames: int | None, progress: bool) -> dict:
    from vo_data import atomic
    from vo_data.progress import progress_bar
    from vo_rl.evaluation.ate import write_tum

    seq = load_sequence(url, key)
    methods = [resolve_params(p, seq.dataset) for p in policies]
    out = Path(out)
    n = len(seq.stamp_ns) if frames is None else min(frames, len(seq.stamp_ns))
    report = {"store": url, "trajectory": key, "dataset": seq.dataset, "frames": n, "runs": runs,
              "vio": {k: getattr(vio_cfg, k) for k in vio_cfg.__dataclass_fields__}, "methods": {}}
    with progress_bar("vio", unit="frames", enabled=progress) as bar:
        for label, params in methods:
            task = bar.add_task(label, total=n * runs)
            results = [run_once(seq, params, vio_cfg, progress=lambda k: bar.advance(task, k), frames=n)
                       for _ in range(runs)]
            first = results[0]
            write_tum(out / f"{label}.tum", first.vio.stamp_ns, first.vio.T_world_body)
            plot_trajectory(out / f"{label}.png", seq, first, f"{key} - {label}")
            report["methods"][label] = {
                "params": {"fast_threshold": params.fast_threshold, "patch_size": params.patch_size,
                           "ransac_px": params.ransac_px},
                "summary": summarise(results), "init": first.vio.notes,
                "runs": [{"ate_m": r.ate.rmse_m, "frontend_ms": r.frontend_ms_mean,
                          "frontend_model_ms": r.frontend_model_ms_mean, "frac_nfts_below_8": r.frac_below_8,
                          "frac_nfts_below_20": r.frac_below_20, "vio_step_ms": r.vio_step_ms_mean,
                          "keyframes": int(len(r.vio.stamp_ns)), "ate_poses": int(len(r.ate.i_est))}
                         for r in results]}
    atomic.write_json(out / "vio.json", report, indent=1)
    return report


# ----------------------------------------------------------------------------- `vo-rl evaluate-vio`
TABLE_COLUMNS = (("ate_m", "mean", "ATE mean [m]"), ("ate_m", "median", "ATE median [m]"),
                 ("frontend_ms", "mean", "runtime mean [ms]"), ("frontend_ms", "median", "runtime median [ms]"),
                 ("frac_nfts_below_8", "mean", "N_fts < 8"), ("frac_nfts_below_20", "mean", "N_fts < 20"))


def evaluate_vio(url: str, keys: list[str] | None, policies: list[str], runs: int, vio_cfg: VioConfig,
                 out: str | Path, frames: int | None = None, progress: bool = True) -> dict:
    """Table V: :func:`run_vio` per sequence (``keys``; default every camera + IMU sequence of the
    store), then each column averaged over the sequences with equal weight (the paper's
    weighting). Writes ``OUT/<sequence>/...`` (as ``vo-rl vio``), ``table_vio.md``, ``table_vio.csv``."""
    import csv
    import io

    from vo_data import atomic

    check_output_dir(out, "--out")
    root = vstore.open_store(url)
    if not keys:
        keys = [k for k in vstore.list_trajectories(root) if vstore.is_camera_imu(root[k])]
        if not keys:
            raise UserError(f"{url}: no camera + IMU sequences; expected one converted from EuRoC, "
                            "TUM-VI or UZH-FPV")
    out = Path(out)
    with writer_lock(out, "results directory"):
        per_seq = {k: run_vio(url, k, policies, runs, vio_cfg, out / k.replace("/", "_"), frames, progress)
                   for k in keys}
    methods = list(next(iter(per_seq.values()))["methods"])
    rows = []
    for m in methods:
        row = {"method": m}
        for col, stat, head in TABLE_COLUMNS:
            row[head] = float(np.mean([per_seq[k]["methods"][m]["summary"][col][stat] for k in keys]))
        rows.append(row)
    heads = ["method"] + [h for _, _, h in TABLE_COLUMNS]
    md = [f"Table V: {len(keys)} sequence(s) of {url}, {runs} run(s) each, sequences weighted equally",
          "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in rows:
        md.append("| " + " | ".join([r["method"]] + [f"{r[h]:.4f}" if "ATE" in h or "N_fts" in h else f"{r[h]:.2f}"
                                                     for h in heads[1:]]) + " |")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=heads)
    w.writeheader()
    w.writerows(rows)
    atomic.write_text(out / "table_vio.md", "\n".join(md) + "\n")
    atomic.write_text(out / "table_vio.csv", buf.getvalue())
    return {"sequences": keys, "rows": rows, "table_md": str(out / "table_vio.md")}

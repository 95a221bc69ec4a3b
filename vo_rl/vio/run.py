"""Frontend + VIO over one camera + IMU store sequence, scored against its ground truth.

:func:`run_vio` runs the KLT frontend (the dataset's OpenVINS preset, RANSAC on undistorted points)
with a method's parameters on every image (fixed, or an RL run's choice every four images:
:mod:`vo_rl.vio.policy`), feeds its tracks to :class:`vo_rl.vio.estimator.Vio`,
and reports per run: ATE (translation RMSE after SE(3) Umeyama alignment over the span where
ground truth exists), the frontend runtime (measured wall time and the runtime model's), the
fraction of frames with fewer than 8 and 20 tracked features, and the VIO step time.
"""

from __future__ import annotations

import dataclasses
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
from vo_rl.vio.policy import UPDATES_PER_STEP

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
    """One run: the VIO's output and the figures.

    ``params_used`` (frames, 3): the (FAST threshold, patch size px, RANSAC px) applied at each
    image; ``decision_ms``: the cost of each parameter decision (an RL policy's embedding +
    actor, once per ``updates_per_step`` images; empty for fixed parameters)."""

    vio: VioResult
    ate: AteResult
    frontend_ms_mean: float
    frontend_model_ms_mean: float
    n_below_8: int
    n_below_20: int
    vio_step_ms_mean: float
    frames: int
    params_used: np.ndarray = None
    decision_ms: np.ndarray = None
    first_frame: int = 0

    @property
    def images(self) -> int:
        """Images the frontend ran on (from ``first_frame``)."""
        return len(self.params_used)

    @property
    def frac_below_8(self) -> float:
        return self.n_below_8 / self.images

    @property
    def frac_below_20(self) -> float:
        return self.n_below_20 / self.images

    @property
    def decision_ms_mean(self) -> float:
        return float(self.decision_ms.mean()) if self.decision_ms is not None and len(self.decision_ms) else 0.0


def run_once(seq: Sequence, method, vio_cfg: VioConfig = VioConfig(), frontend_config=None,
             progress: Callable[[int], None] | None = None, frames: int | None = None,
             runtime_cfg=None) -> RunResult:
    """Frontend + VIO over the sequence; ``method`` is fixed ``FrontendParams`` or a
    :mod:`vo_rl.vio.policy` method (``FixedParams``, ``PolicyInLoop``), asked for the parameters
    of every image."""
    from vo_rl.frontend import FrontendParams, KLTFrontend, load_frontend_preset
    from vo_rl.scoring.runtime_model import RuntimeModelConfig, update_runtime_us
    from vo_rl.vio.policy import FixedParams

    if isinstance(method, FrontendParams):
        method = FixedParams(method)
    method.reset()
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
    # one untimed update on a throwaway frontend (and one untimed policy call) first: the measured
    # runtimes exclude numba's compilation / cache loading and torch's first call in a process
    img0 = vstore.read_frames(seq.images, first, first + 1)[0]
    KLTFrontend(frontend_config, seq.camera.K, seq.camera.undistort).update(img0, FrontendParams())
    method.warm_up(img0)
    total_s, tracked, counters, used = [], [], [], []
    for start in range(first - first % chunk, n, chunk):
        block = vstore.read_frames(seq.images, start, min(start + chunk, n))
        for j, img in enumerate(block):
            if start + j < first:
                continue
            params = method.params(img)
            r = fe.update(img, params)
            method.updated(r)
            total_s.append(r.timings_s["total"])
            tracked.append(r.n_tracked if not r.detected_on_current else r.n_features)
            counters.append((r.n_klt, params.patch_size, r.n_ransac, r.N_ransac))
            used.append((params.fast_threshold, params.patch_size, params.ransac_px))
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
                     int((tr < 8).sum()), int((tr < 20).sum()),
                     float(res.step_s.mean()) * 1e3, n, np.asarray(used, np.float64),
                     np.asarray(method.decision_s, np.float64) * 1e3, first)


# ----------------------------------------------------------------------------- `vo-rl vio`
@dataclass(frozen=True)
class VioMethod:
    """One ``--policy`` of the VIO: ``name`` its table row (RL runs ``NAME_seed<N>`` share one),
    ``run`` its unique label (file names), ``spec`` what ``vo-rl evaluate`` resolved."""

    name: str
    run: str
    spec: object

    def make(self, updates_per_step: int):
        """A fresh :mod:`vo_rl.vio.policy` method (loads an RL run's model and encoder)."""
        from vo_rl.vio.policy import FixedParams, PolicyInLoop

        if self.spec.kind == "rl":
            return PolicyInLoop(self.spec.run_dir, updates_per_step)
        return FixedParams(self.spec.params)


def resolve_methods(specs: list[str], dataset: str) -> list[VioMethod]:
    """The ``--policy`` arguments as ``vo-rl evaluate`` reads them (:func:`vo_rl.evaluation.evaluate.
    resolve_methods`: ``runs/NAME``, a PSO yaml, ``static:NAME``; ``LABEL=SPEC``; run labels
    unique), plus ``static:dataset``: the sequence's OpenVINS preset."""
    from vo_rl.evaluation import evaluate

    mapped = []
    for spec in specs:
        label, body = evaluate._label(spec)
        if body in ("static:dataset", "dataset"):
            body = f"static:{DATASET_PRESETS[dataset]}"
            spec = f"{label}={body}" if label else f"{DATASET_PRESETS[dataset]}={body}"
        mapped.append(spec)
    return [VioMethod(m.name, m.run, m) for m in evaluate.resolve_methods(mapped)]


def run_figures(r: RunResult) -> dict:
    """The figures of one run as ``vio.json`` lists them."""
    return {"ate_m": r.ate.rmse_m, "frontend_ms": r.frontend_ms_mean, "frontend_model_ms": r.frontend_model_ms_mean,
            "frac_nfts_below_8": r.frac_below_8, "frac_nfts_below_20": r.frac_below_20,
            "nfts_below_8": r.n_below_8, "nfts_below_20": r.n_below_20, "images": r.images,
            "vio_step_ms": r.vio_step_ms_mean, "decision_ms": r.decision_ms_mean,
            "decisions": len(r.decision_ms), "distinct_params": len(np.unique(r.params_used, axis=0)),
            "keyframes": len(r.vio.stamp_ns), "ate_poses": len(r.ate.i_est)}


SUMMARY_KEYS = ("ate_m", "frontend_ms", "frontend_model_ms", "frac_nfts_below_8", "frac_nfts_below_20",
                "vio_step_ms", "decision_ms")


def summarise(runs: list[dict]) -> dict:
    """Mean and median over runs (:func:`run_figures` dicts) of each figure (Table V's columns)."""
    return {k: {"mean": float(np.mean([r[k] for r in runs])), "median": float(np.median([r[k] for r in runs]))}
            for k in SUMMARY_KEYS}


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
            frames: int | None = None, progress: bool = True,
            updates_per_step: int = UPDATES_PER_STEP) -> dict:
    """``vo-rl vio``: every method ``runs`` times; writes per method (run label) the first run's
    TUM trajectory (``<label>.tum``), plot (``<label>.png``) and the parameters it applied at
    each image (``<label>.params.csv``), and ``vio.json`` with every run and the summary.
    ``updates_per_step``: images per RL decision (the paper: 4)."""
    if runs < 1:
        raise UserError(f"--runs {runs}: expected at least 1")
    if updates_per_step < 1:
        raise UserError(f"--updates-per-step {updates_per_step}: expected at least 1")
    check_output_dir(out, "--out")  # before any compute
    with writer_lock(out, "results directory"):  # one writer per output folder
        return _run_vio(url, key, policies, runs, vio_cfg, Path(out), frames, progress, updates_per_step)


def write_params_csv(path: Path, seq: Sequence, run: RunResult) -> Path:
    """``stamp_ns,fast_threshold,patch_size,ransac_px`` of every image of a run."""
    from vo_data import atomic

    stamps = seq.stamp_ns[run.first_frame:run.first_frame + len(run.params_used)]
    rows = ["stamp_ns,fast_threshold,patch_size,ransac_px"]
    rows += [f"{t},{int(f)},{int(ps)},{r!r}" for t, (f, ps, r) in zip(stamps.tolist(), run.params_used.tolist())]
    atomic.write_text(path, "\n".join(rows) + "\n")
    return path


def _run_vio(url: str, key: str, policies: list[str], runs: int, vio_cfg: VioConfig, out: Path,
             frames: int | None, progress: bool, updates_per_step: int) -> dict:
    from vo_data import atomic
    from vo_data.progress import progress_bar
    from vo_rl.evaluation.ate import write_tum

    seq = load_sequence(url, key)
    methods = resolve_methods(policies, seq.dataset)
    out = Path(out)
    n = len(seq.stamp_ns) if frames is None else min(frames, len(seq.stamp_ns))
    report = {"store": url, "trajectory": key, "dataset": seq.dataset, "frames": n, "runs": runs,
              "updates_per_step": updates_per_step,
              "vio": dataclasses.asdict(vio_cfg), "methods": {}}
    with progress_bar("vio", unit="frames", enabled=progress) as bar:
        for m in methods:
            method = m.make(updates_per_step)
            task = bar.add_task(m.run, total=n * runs)
            results = [run_once(seq, method, vio_cfg, progress=lambda k: bar.advance(task, k), frames=n)
                       for _ in range(runs)]
            first = results[0]
            write_tum(out / f"{m.run}.tum", first.vio.stamp_ns, first.vio.T_world_body)
            plot_trajectory(out / f"{m.run}.png", seq, first, f"{key} - {m.run}")
            write_params_csv(out / f"{m.run}.params.csv", seq, first)
            figures = [run_figures(r) for r in results]
            report["methods"][m.run] = {"method": m.name, "kind": m.spec.kind, "source": m.spec.source,
                                        "trained_s": m.spec.trained_s, "params": method.describe(),
                                        "summary": summarise(figures), "init_mode": first.vio.init,
                                        "init": first.vio.notes,
                                        "runs": figures}
    atomic.write_json(out / "vio.json", report, indent=1)
    return report


# ----------------------------------------------------------------------------- `vo-rl evaluate-vio`
TABLE_COLUMNS = (("ate_m", "mean", "ATE mean [m]"), ("ate_m", "median", "ATE median [m]"),
                 ("frontend_ms", "mean", "runtime mean [ms]"), ("frontend_ms", "median", "runtime median [ms]"),
                 ("frac_nfts_below_8", "mean", "N_fts < 8 share"), ("frac_nfts_below_20", "mean", "N_fts < 20 share"),
                 ("decision_ms", "mean", "policy [ms/decision]"))
#: The paper's low-feature columns: image counts pooled over every image of every run of every
#: sequence (Table V: "pooled over all input frames and all ten runs"), not averaged.
COUNT_COLUMNS = (("nfts_below_8", "N_fts < 8"), ("nfts_below_20", "N_fts < 20"))


def table_rows(per_seq: dict[str, dict]) -> list[dict]:
    """One row per method name: per sequence, the mean / median over every run of every run
    label of that name (an RL row pools its seeds' runs), then the plain mean over sequences."""
    keys = list(per_seq)
    labels = next(iter(per_seq.values()))["methods"]
    names = list(dict.fromkeys(v["method"] for v in labels.values()))
    rows = []
    for name in names:
        pooled = {k: [r for v in per_seq[k]["methods"].values() if v["method"] == name for r in v["runs"]]
                  for k in keys}
        row = {"method": name, "runs per sequence": len(pooled[keys[0]])}
        for col, stat, head in TABLE_COLUMNS:
            row[head] = float(np.mean([summarise(pooled[k])[col][stat] for k in keys]))
        for col, head in COUNT_COLUMNS:
            row[head] = int(sum(r[col] for k in keys for r in pooled[k]))
        rows.append(row)
    return rows


def evaluate_vio(url: str, keys: list[str] | None, policies: list[str], runs: int, vio_cfg: VioConfig,
                 out: str | Path, frames: int | None = None, progress: bool = True,
                 updates_per_step: int = UPDATES_PER_STEP) -> dict:
    """Table V: :func:`run_vio` per sequence (``keys``; default every camera + IMU sequence of the
    store), then each column averaged over the sequences with equal weight (the paper's
    weighting; :func:`table_rows`). Writes ``OUT/<sequence>/...`` (as ``vo-rl vio``),
    ``table_vio.md``, ``table_vio.csv``."""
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
        per_seq = {k: run_vio(url, k, policies, runs, vio_cfg, out / k.replace("/", "_"), frames, progress,
                              updates_per_step) for k in keys}
    rows = table_rows(per_seq)
    heads = ["method", "runs per sequence"] + [h for _, _, h in TABLE_COLUMNS[:4]] + [h for _, h in COUNT_COLUMNS] \
        + [h for _, _, h in TABLE_COLUMNS[4:]]
    md = [(f"Table V: {len(keys)} sequence(s) of {url}, {runs} run(s) per run label, sequences weighted "
           f"equally; RL: one action per {updates_per_step} frontend updates"), "",
          "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in rows:
        cells = [r["method"], str(r["runs per sequence"])]
        for h in heads[2:]:
            cells.append(str(r[h]) if isinstance(r[h], int) else
                         f"{r[h]:.4f}" if "ATE" in h or "N_fts" in h else f"{r[h]:.2f}")
        md.append("| " + " | ".join(cells) + " |")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=heads)
    w.writeheader()
    w.writerows(rows)
    atomic.write_text(out / "table_vio.md", "\n".join(md) + "\n")
    atomic.write_text(out / "table_vio.csv", buf.getvalue())
    return {"sequences": keys, "rows": rows, "table_md": str(out / "table_vio.md")}

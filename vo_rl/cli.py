"""`vo-rl`: the learning side's command line. Each command parses, builds a config, calls one function.

Heavy imports happen inside the commands so that ``--help`` stays instant.
"""

from __future__ import annotations

import json
import sys

import typer

from vo_data.cli_app import make_app, run_app
from vo_rl import __version__

app = make_app("vo-rl", "Adaptive KLT frontend: track, reward, train (PPO), baselines, evaluate, export.", __version__)


@app.command()
def track(
    store: str = typer.Argument(..., help="Store path or URL (written by `vo-data convert`)."),
    trajectory: str = typer.Option(..., "--trajectory",
                                   help="Trajectory ENV/DIFFICULTY/TRAJ, e.g. Fixture/Data_easy/P000."),
    regime: str = typer.Option("nominal", "--regime",
                               help="Image stream images/<regime>: nominal, blur or blur_noise; "
                                    "falls back to the grey of rgb (with a notice) when absent."),
    fast_threshold: int = typer.Option(None, "--fast-threshold",
                                       help="FAST threshold, 0..209 (default: 20, or the preset's)."),
    patch_size: int = typer.Option(None, "--patch-size",
                                   help="KLT patch size in px, odd 3..41 (default: 15, or the preset's)."),
    ransac_px: float = typer.Option(None, "--ransac-px",
                                    help="RANSAC threshold in px, >= 0 (default: 2.0, or the preset's)."),
    s: float = typer.Option(1.0, "--s", help="Constraint multiplier of the budget (paper: 1 or 3)."),
    preset: str = typer.Option(None, "--preset",
                               help="Frontend preset: a name (euroc, tum_vi, uzhfpv_indoor, ...) or a "
                                    "YAML path (e.g. configs/frontend/euroc.yaml): fixed settings and "
                                    "default parameters (default: OpenVINS defaults)."),
    runtime_model: str = typer.Option(None, "--runtime-model",
                                      help="Runtime-model YAML with a runtime_model: section (e.g. from "
                                           "`vo-rl calibrate-runtime`) (default: the paper's Table II)."),
    frames: int = typer.Option(None, "--frames", min=1, help="Only the first N frames (default: all)."),
    json_out: str = typer.Option(None, "--json", help="Write JSON Lines, one record per frontend update."),
    plot_out: str = typer.Option(None, "--plot", help="Write a PNG of features, EPE and runtime over time."),
    video_out: str = typer.Option(None, "--video", help="Write a track-overlay video (.mp4, .avi, .mkv "
                                  "or .webm): every update on its frame, tracks kept / rejected / new, "
                                  "the grid, parameters, EPE and runtime vs budget; real-time rate."),
) -> None:
    """Run the frontend over one trajectory at fixed parameters and print the paper's Table IV columns."""
    from dataclasses import replace

    from rich.console import Console

    from vo_data.config import check_choice, load_yaml_config
    from vo_data.regimes import Regime
    from vo_rl.evaluation.track import run_track, summary_table
    from vo_rl.frontend.config import FrontendConfig, FrontendParams, load_frontend_preset
    from vo_rl.scoring.reward import RewardConfig
    from vo_rl.scoring.runtime_model import RuntimeModelConfig

    check_choice("--regime", regime, [r.value for r in Regime])
    if preset is not None:
        from vo_rl.configs import resolve_preset

        fcfg, params = load_frontend_preset(resolve_preset(preset))
    else:
        fcfg, params = FrontendConfig(), FrontendParams()
    given = {k: v for k, v in (("fast_threshold", fast_threshold), ("patch_size", patch_size),
                               ("ransac_px", ransac_px)) if v is not None}
    params = replace(params, **given)
    rcfg = RewardConfig(s=s)
    from vo_rl.configs import resolve_config

    mcfg = (load_yaml_config(RuntimeModelConfig, resolve_config(runtime_model, "runtime_model.yaml"),
                             "runtime_model")
            if runtime_model is not None else RuntimeModelConfig())
    err = Console(stderr=True)
    if video_out is not None:
        from vo_rl.evaluation.video import fourcc_for

        fourcc_for(video_out)  # a bad suffix fails before any tracking
    res = run_track(store, trajectory, Regime(regime), params, fcfg, rcfg, mcfg, max_frames=frames,
                    json_out=json_out, plot_out=plot_out, video_out=video_out,
                    notice=lambda m: err.print(m, style="yellow"))
    title = (f"{trajectory} [{res.source}] {res.rate_hz:g} Hz, s = {s:g}: FAST {params.fast_threshold}, "
             f"patch {params.patch_size} px, RANSAC {params.ransac_px:g} px")
    Console().print(summary_table(res.summary, title))
    sys.stdout.flush()
    for path, what in ((json_out, "records"), (plot_out, "figure"), (video_out, "video")):
        if path is not None:
            err.print(f"{what}: {path}")


@app.command("calibrate-runtime")
def calibrate_runtime(
    store: str = typer.Argument(..., help="Store path or URL whose trajectories are run."),
    frames: int = typer.Option(40, "--frames", min=2, help="Consecutive frontend updates per setting."),
    settings: int = typer.Option(30, "--settings", min=1,
                                 help="Random parameter settings (uniform over the Table I grids)."),
    out: str = typer.Option("configs/runtime_model.local.yaml", "--out",
                            help="Where to save the fitted runtime_model config."),
    seed: int = typer.Option(0, "--seed", help="Seed of the settings, trajectories and start frames."),
    beta0: float = typer.Option(10.0, "--beta0",
                                help="Slowdown from this machine to the target hardware, saved "
                                     "with the fit (the paper's 10 is Ryzen 9 9950X3D -> Jetson TX2)."),
    preset: str = typer.Option(None, "--preset", help="Frontend preset: a name (euroc, ...) or a YAML "
                               "path (default: OpenVINS defaults)."),
    clock: str = typer.Option("cpu", "--clock",
                              help="Time to fit: cpu (process CPU time of each update, robust on a "
                                   "busy machine) or wall (the frontend's measured wall time)."),
) -> None:
    """Fit the paper's runtime model (Table II) to frontend timings measured on this machine."""
    from rich.console import Console

    from vo_data.config import check_choice
    from vo_rl.configs import resolve_preset
    from vo_rl.evaluation.calibrate import CalibrationConfig, Clock, report_tables
    from vo_rl.evaluation.calibrate import calibrate_runtime as run
    from vo_rl.frontend.config import FrontendConfig, load_frontend_preset

    fcfg = load_frontend_preset(resolve_preset(preset))[0] if preset is not None else FrontendConfig()
    check_choice("--clock", clock, [c.value for c in Clock])
    cfg = CalibrationConfig(frames=frames, settings=settings, seed=seed, beta0=beta0, clock=Clock(clock))
    cal = run(store, fcfg, cfg, out=out)
    con = Console()
    for t in report_tables(cal):
        con.print(t)
    con.print(f"saved {out} ({cal.total.n_samples} updates; timings share the CPU with whatever "
              "else runs)")


@app.command("pretrain-encoder")
def pretrain_encoder(
    stores: list[str] = typer.Argument(..., help="Store(s) with regime streams (`vo-data augment`)."),
    out: str = typer.Option(..., "--out", help="New directory for encoder.pt + encoder.json."),
    steps: int = typer.Option(None, "--steps", min=1, help="Bandit rounds = SAC steps (default: config)."),
    seed: int = typer.Option(None, "--seed", min=0, help="Seed of stream, FAST draws and torch (default: config)."),
    config: str = typer.Option(None, "--config",
                               help="YAML with a `pretrain:` section (splits default to `train.splits`) "
                                    "[default: configs/train.yaml, shipped with vo-adapt]."),
    device: str = typer.Option(None, "--device", help="torch device: auto, cpu, cuda (default: config)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Pretrain the image encoder on the surrogate contextual bandit with SAC, then freeze and save it.

    Context = frame + a sampled FAST threshold, action = KLT patch size, reward = minus the mean
    feature drift against ground-truth flow (gamma 0, one step per frame pair).
    """
    from vo_rl.configs import resolve_config
    from vo_rl.encoder.pretrain import load_pretrain_config
    from vo_rl.encoder.pretrain import pretrain_encoder as run

    cfg = load_pretrain_config(resolve_config(config, "train.yaml"),
                               {"steps": steps, "seed": seed, "device": device})
    enc_id = run(stores, cfg, out, progress=not quiet)
    print(f"{out}: encoder {enc_id} ({cfg.steps} bandit rounds, seed {cfg.seed})")


@app.command()
def embed(
    store: str = typer.Argument(..., help="Store with regime streams (opened for writing)."),
    encoder: str = typer.Option(..., "--encoder", help="Encoder directory (`vo-rl pretrain-encoder --out`)."),
    regime: list[str] = typer.Option(None, "--regime",
                                     help="Regime stream(s) to embed (default: nominal, blur, blur_noise)."),
    force: bool = typer.Option(False, "--force", help="Recompute complete caches too."),
    torch_threads: int = typer.Option(1, "--torch-threads", min=0, help="Intra-op CPU threads "
                                      "(0: torch default). 1 matches the env's live inference and "
                                      "avoids OpenMP spin contention on busy cores."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Cache the frozen encoder's embedding of every frame and regime at embed/<encoder id>/<regime>."""
    import torch

    from vo_data.config import check_choice
    from vo_data.regimes import Regime
    from vo_rl.encoder.embed import embed_store

    for r in regime or []:
        check_choice("--regime", r, [m.value for m in Regime])
    regimes = tuple(Regime(r) for r in regime) if regime else tuple(Regime)
    if torch_threads > 0:
        torch.set_num_threads(torch_threads)
    report = embed_store(store, encoder, regimes, force=force, show_progress=not quiet)
    print(f"{store}: encoder {report.encoder_id}: {len(report.written)} streams embedded "
          f"({report.frames} frames), {len(report.skipped)} already cached, "
          f"{len(report.missing)} missing (no regime stream)")


@app.command()
def train(
    data: list[str] = typer.Option(..., "--data", help="Store(s) with the split's trajectories "
                                   "(repeat for several stores, e.g. 10/20/40 Hz)."),
    config: str = typer.Option(None, "--config", help="Training YAML [default: configs/train.yaml, "
                               "shipped with vo-adapt; copy it from the repository to change it]."),
    out: str = typer.Option(..., "--out", help="Run directory, e.g. runs/NAME (layout: vo_rl/rl/train.py)."),
    section: str = typer.Option("train", "--section",
                                help="Config section: `train`, or an override section such as `demo`."),
    total_steps: int = typer.Option(None, "--total-steps", min=1, help="Transitions to train for."),
    n_envs: int = typer.Option(None, "--n-envs", min=1, help="Parallel environments."),
    seed: int = typer.Option(None, "--seed", min=0, help="Seed of torch, action noise and env streams."),
    device: str = typer.Option(None, "--device", help="torch device: auto, cpu, cuda, cuda:N."),
    encoder: str = typer.Option(None, "--encoder", help="Frozen encoder directory (overrides `encoder:`)."),
    dummy_vec_env: bool = typer.Option(False, "--dummy-vec-env",
                                       help="Run all envs in this process (DummyVecEnv) instead of spawned workers."),
    init_action: str = typer.Option(None, "--init-action",
                                    help="Start the policy at a static setting: static:openvins, "
                                         "static:FAST,PATCH,RANSAC or a `vo-rl pso` result .yaml "
                                         "[default: ppo.init_action; '' = the action space's centre]."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the newest checkpoint in --out."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train the adaptive-frontend policy with PPO (privileged critic), checkpoints and tensorboard logs."""
    from vo_rl.rl.train import load_train_config
    from vo_rl.rl.train import train as run

    overrides = {"total_steps": total_steps, "n_envs": n_envs, "seed": seed, "device": device,
                 "encoder": encoder, "vec_env": "dummy" if dummy_vec_env else None}
    if init_action is not None:
        overrides["ppo"] = {"init_action": init_action}
    from vo_rl.configs import resolve_config

    cfg = load_train_config(resolve_config(config, "train.yaml"), section, overrides)
    run_dir = run(data, cfg, out, resume=resume, argv=sys.argv, progress=not quiet)
    final = json.loads((run_dir / "final.json").read_text())
    print(f"{run_dir}: model.zip ({final['num_timesteps']} transitions)")


@app.command()
def pso(
    data: list[str] = typer.Option(..., "--data", help="Store(s) with the split's trajectories "
                                   "(repeat for several stores, e.g. 10/20/40 Hz)."),
    out: str = typer.Option(..., "--out", help="Result YAML (parameters, reward, budget, seed, data, split)."),
    split: str = typer.Option("train", "--split", help="Split optimised on: train (the paper) or test."),
    config: str = typer.Option(None, "--config",
                               help="Training YAML: splits and env settings (reward, runtime model, schedule) "
                                    "[default: configs/train.yaml, shipped with vo-adapt]."),
    section: str = typer.Option("train", "--section", help="Config section (e.g. `demo`)."),
    budget: int = typer.Option(120, "--budget", min=2,
                               help="Objective evaluations (each plays the whole split). Raising it later "
                                    "continues the smaller run: its evaluations are replayed from the "
                                    "journal (OUT stem + .evaluations/) and only the new ones are paid for."),
    particles: int = typer.Option(12, "--particles", min=2, help="Swarm size (evaluations per generation)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes evaluating a generation in parallel."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the swarm and of the regime schedule."),
    s: float = typer.Option(None, "--s", help="Constraint multiplier (default: the config's env.reward.s)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Particle swarm optimisation of ONE static (FAST, patch, RANSAC) over the RL reward on a split.

    Resumable: every evaluation is journaled beside --out, so a stopped run continues where it
    stopped, with the same result as an uninterrupted one.
    """
    from vo_rl.baselines.pso import PSOConfig, optimise_static

    cfg = PSOConfig(budget=budget, particles=particles, seed=seed, workers=workers)
    from vo_rl.configs import resolve_config

    res = optimise_static(data, str(resolve_config(config, "train.yaml")), section, split, s, cfg, out,
                          progress=not quiet)
    p = res["params"]
    print(f"{out}: fast_threshold {p['fast_threshold']}, patch_size {p['patch_size']}, ransac_px "
          f"{p['ransac_px']:.4f}; mean reward {res['reward']:.4f} (initial swarm best "
          f"{res['initial_swarm']['best_reward']:.4f}) over {res['n_frames']} {split} frames at s = "
          f"{res['s']:g}, {res['evaluations_unique']} distinct of {res['budget']} evaluations"
          + (f" ({res['evaluations_replayed']} replayed from {res['journal']})"
             if res.get("evaluations_replayed") else ""))


@app.command()
def evaluate(
    data: list[str] = typer.Option(..., "--data", help="Store(s) with the split (repeat for 10/20/40 Hz stores)."),
    policy: list[str] = typer.Option(..., "--policy", help="A method (repeat): runs/NAME (RL; runs/NAME_seedN "
                                     "group into NAME), pso.yaml, static:openvins|euroc|tum_vi|uzhfpv_*|"
                                     "FAST,PATCH,RANSAC; LABEL=SPEC names the row."),
    out: str = typer.Option("results", "--out", help="Output directory (tables, records/, plots/)."),
    split: str = typer.Option("test", "--split", help="Split to evaluate on."),
    rates: list[float] = typer.Option([10.0, 20.0, 40.0], "--rates", help="Frame rates (Hz) to evaluate; "
                                      "each needs trajectories of that rate in --data."),
    s: list[float] = typer.Option([1.0, 3.0], "--s", help="Constraint multipliers to evaluate."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the regime schedule (same for every method)."),
    config: str = typer.Option(None, "--config", help="Training YAML for splits and env settings "
                               "(default: the first RL run's config.yaml)."),
    section: str = typer.Option("train", "--section", help="Section of --config."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes running (run, s, rate) jobs."),
    bold_among: list[str] = typer.Option(None, "--bold-among", help="Mark best-of-row only among these "
                                         "methods (the paper: RL and PSO); default: all methods."),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the figures."),
    video: bool = typer.Option(False, "--video", help="Also write a track-overlay video per method, s, "
                               "rate and trajectory (OUT/videos/...; parameters change with the regime "
                               "for an RL policy)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Evaluate methods on the same frames and seeded regime schedule; write table.md/csv, records, plots.

    Repeated values: `--rates 10 --rates 20` or `--rates 10 20`.
    """
    from vo_rl.configs import resolve_config
    from vo_rl.evaluation.evaluate import EvalConfig
    from vo_rl.evaluation.evaluate import evaluate as run

    config = str(resolve_config(config, "train.yaml")) if config else ""
    cfg = EvalConfig(data=tuple(data), policies=tuple(policy), out=out, split=split,
                     rates_hz=tuple(rates), s=tuple(s), seed=seed, config=config,
                     section=section, workers=workers, bold_among=tuple(bold_among or ()),
                     plots=not no_plots, video=video)
    res = run(cfg, progress=not quiet, warn=lambda m: print(f"vo-rl: {m}", file=sys.stderr))
    print(res.paths["table.md"].read_text(), end="")
    print(f"{out}: table.md, table.csv, records/, plots/" + (", videos/" if video else ""))


@app.command()
def vio(
    store: str = typer.Argument(..., help="Store with camera + IMU sequences (`vo-data convert` of "
                                "EuRoC, TUM-VI or UZH-FPV)."),
    trajectory: str = typer.Option(..., "--trajectory", help="Sequence key, e.g. EuRoC/cam0/MH_01_easy."),
    policy: list[str] = typer.Option(["static:dataset"], "--policy", help="Frontend method (repeat): "
                                     "runs/NAME (a `vo-rl train` run: its policy picks the parameters "
                                     "every --updates-per-step images), static:dataset (the sequence's "
                                     "OpenVINS preset), static:NAME|FAST,PATCH,RANSAC, or a `vo-rl pso` "
                                     "yaml; LABEL=SPEC names it."),
    runs: int = typer.Option(1, "--runs", min=1, help="Runs per method (the paper: 10)."),
    init: str = typer.Option("auto", "--init", help="auto (rest when the IMU and the first images are "
                             "static, else motion), rest (gravity attitude, gyro bias), motion (visual-"
                             "inertial alignment over the first 1 s window that observes scale), or gt "
                             "(pose and velocity from ground truth; comparisons only)."),
    updates_per_step: int = typer.Option(4, "--updates-per-step", min=1, help="Frontend updates per RL "
                                         "decision (the paper, on real data: 4)."),
    keyframe_hz: float = typer.Option(10.0, "--keyframe-hz", help="Keyframe rate (states of the smoother)."),
    lag_s: float = typer.Option(2.0, "--lag-s", help="Fixed-lag smoother window, seconds."),
    frames: int = typer.Option(None, "--frames", min=2, help="Only the first N images (default: all)."),
    out: str = typer.Option("results/vio", "--out", help="Output folder: <method>.tum, <method>.png, vio.json."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Frontend + GTSAM mono-inertial VIO per method: ATE (SE(3) Umeyama), frontend runtime
    (measured, modelled), share of frames with N_fts < 8 / < 20; TUM trajectories and plots."""
    from rich.console import Console
    from rich.table import Table

    from vo_rl.vio.estimator import VioConfig
    from vo_rl.vio.run import run_vio

    cfg = VioConfig(init=init, keyframe_hz=keyframe_hz, lag_s=lag_s)
    rep = run_vio(store, trajectory, list(policy), runs, cfg, out, frames, progress=not quiet,
                  updates_per_step=updates_per_step)
    t = Table(title=f"{trajectory}: {rep['frames']} frames, {runs} run(s)")
    for c in ("method", "ATE mean [m]", "ATE median [m]", "frontend [ms]", "model [ms]", "N_fts<8",
              "N_fts<20", "VIO step [ms]", "policy [ms/decision]", "param sets"):
        t.add_column(c)
    for label, m in rep["methods"].items():
        s = m["summary"]
        t.add_row(label, f"{s['ate_m']['mean']:.4f}", f"{s['ate_m']['median']:.4f}",
                  f"{s['frontend_ms']['mean']:.2f}", f"{s['frontend_model_ms']['mean']:.3f}",
                  f"{s['frac_nfts_below_8']['mean']:.3f}", f"{s['frac_nfts_below_20']['mean']:.3f}",
                  f"{s['vio_step_ms']['mean']:.1f}",
                  f"{s['decision_ms']['mean']:.2f}" if m["kind"] == "rl" else "-",
                  str(m["runs"][0]["distinct_params"]))
    Console().print(t)
    print(f"{out}: vio.json, " + ", ".join(f"{k}.tum, {k}.png, {k}.params.csv" for k in rep["methods"]))


@app.command("evaluate-vio")
def evaluate_vio(
    store: str = typer.Argument(..., help="Store with camera + IMU sequences."),
    trajectory: list[str] = typer.Option(None, "--trajectory", help="Sequence key (repeat); default: "
                                         "every camera + IMU sequence of STORE."),
    policy: list[str] = typer.Option(["static:dataset"], "--policy", help="Frontend method (repeat), as "
                                     "for `vo-rl vio`."),
    updates_per_step: int = typer.Option(4, "--updates-per-step", min=1, help="Frontend updates per RL "
                                         "decision (the paper, on real data: 4)."),
    runs: int = typer.Option(10, "--runs", min=1, help="Runs per method and sequence (the paper: 10)."),
    init: str = typer.Option("auto", "--init", help="auto, rest, motion or gt (as for `vo-rl vio`)."),
    frames: int = typer.Option(None, "--frames", min=2, help="Only the first N images of each sequence."),
    out: str = typer.Option("results/vio", "--out", help="Output folder: table_vio.md/csv, one folder "
                            "per sequence (TUM trajectories, plots, vio.json)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """The paper's Table V: ATE and frontend runtime (mean/median over runs), N_fts < 8 and < 20,
    each averaged over the sequences with equal weight; writes table_vio.md and table_vio.csv."""
    from vo_rl.vio.estimator import VioConfig
    from vo_rl.vio.run import evaluate_vio as run

    res = run(store, list(trajectory or []), list(policy), runs, VioConfig(init=init), out, frames,
              progress=not quiet, updates_per_step=updates_per_step)
    from pathlib import Path

    print(Path(res["table_md"]).read_text(), end="")
    print(f"{out}: table_vio.md, table_vio.csv, " + ", ".join(k.replace("/", "_") + "/" for k in res["sequences"]))


@app.command()
def headroom(
    data: list[str] = typer.Option(..., "--data", help="Store(s) with the split (repeat for 10/20/40 Hz stores)."),
    out: str = typer.Option("results/headroom", "--out", help="Output directory (headroom.md/csv/json, "
                            "grid.csv, table.md, plots/, jobs/)."),
    split: str = typer.Option("test", "--split", help="Split to score: test or train."),
    rates: list[float] = typer.Option([20.0], "--rates", help="Frame rates (Hz); each needs trajectories "
                                      "of that rate in --data."),
    s: list[float] = typer.Option([1.0, 3.0], "--s", help="Constraint multipliers (scored from one play)."),
    grid: str = typer.Option("", "--grid", help="Static settings: FAST:PATCH:RANSAC comma lists (their "
                             "product, e.g. 10,20,40:11,15:1.0,2.0) or a YAML file; default: 6 FAST x "
                             "5 patch x 4 RANSAC values on the paper's action grid."),
    reference: list[str] = typer.Option(["openvins"], "--reference", help="Settings scored for scale, outside "
                                        "the grid: static presets (openvins, euroc, FAST,PATCH,RANSAC) or "
                                        "`vo-rl pso` result YAMLs; `none` for none."),
    pooled: bool = typer.Option(False, "--pooled", help="One block over all --rates together in split order "
                                "(PSO's play when the rates cover the split) instead of one per rate."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the regime schedule (same for every setting)."),
    config: str = typer.Option(None, "--config", help="Training YAML for the splits and env settings."),
    section: str = typer.Option("train", "--section", help="Section of --config."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes running (setting, rate) jobs."),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the figures."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Could adaptation pay? Score a grid of static settings; report the best static setting, the
    regime, trajectory x regime and per-frame oracles and their headroom (reward, %, Table IV columns).

    Repeated values: `--rates 10 20 --s 1 3`. A rerun reuses every finished (setting, rate) job.
    """
    from vo_rl.evaluation.headroom import HeadroomConfig
    from vo_rl.evaluation.headroom import headroom as run

    refs = tuple(r for r in reference or () if r != "none")
    cfg = HeadroomConfig(data=tuple(data), out=out, split=split, rates_hz=tuple(rates), s=tuple(s),
                         grid=grid, references=refs, seed=seed, config=config or "", section=section,
                         workers=workers, plots=not no_plots, pooled=pooled)
    res = run(cfg, progress=not quiet)
    print(res.paths["headroom.md"].read_text().split("\n## ")[0].rstrip())
    print(f"{out}: headroom.md, headroom.csv, grid.csv, table.md, headroom.json, plots/ "
          f"({res.jobs_run} jobs run, {res.jobs_reused} reused)")


@app.command()
def probe(
    data: list[str] = typer.Option(..., "--data", help="Store(s) with both splits and cached embeddings "
                                   "(`vo-rl embed`; repeat for 10/20/40 Hz stores)."),
    encoder: str = typer.Option(..., "--encoder", help="Frozen encoder directory whose cached embeddings are probed."),
    out: str = typer.Option(..., "--out", help="Output folder (probe.md, probe.json)."),
    config: str = typer.Option(None, "--config", help="Training YAML: splits and regimes [default: "
                               "configs/train.yaml, shipped with vo-adapt]."),
    section: str = typer.Option("train", "--section", help="Section of --config."),
    model: str = typer.Option("ridge", "--model", help="Linear classifier: ridge (RidgeClassifierCV) or "
                              "logistic (LogisticRegressionCV); regularisation by CV on the training split."),
) -> None:
    """Linear probe of the frozen embeddings: fit regime labels on the training split, report the
    accuracy per regime on the test split (chance 1/3). Can the policy see the regimes at all?"""
    from vo_rl.configs import resolve_config
    from vo_rl.encoder.probe import ProbeConfig
    from vo_rl.encoder.probe import probe as run

    cfg = ProbeConfig(data=tuple(data), encoder=encoder, out=out, config=str(resolve_config(config, "train.yaml")),
                      section=section, model=model)
    res = run(cfg)
    per = ", ".join(f"{k} {100 * v:.1f} %" for k, v in res["test_per_regime"].items() if v is not None)
    print(f"{out}: probe.md, probe.json: test accuracy {100 * res['test_accuracy']:.1f} % ({per}; chance "
          f"{100 * res['chance']:.1f} %)")


@app.command()
def report(
    out: str = typer.Option(..., "--out", help="Results folder written into (e.g. results/experiment)."),
    evaluation: str = typer.Option(..., "--evaluation", help="`vo-rl evaluate --out` folder (table_runs.csv, records/)."),
    run: list[str] = typer.Option(..., "--run", help="PPO run directory (repeat): learning curves and policies/."),
    pso: list[str] = typer.Option(None, "--pso", help="PSO result YAML (repeat); copied into --out if elsewhere."),
    headroom: list[str] = typer.Option(None, "--headroom", help="`vo-rl headroom --out` folder (repeat; linked)."),
    method: str = typer.Option("RL", "--method", help="Table method whose change is reported."),
    baseline: str = typer.Option("PSO", "--baseline", help="Table method it is compared with."),
    command: str = typer.Option("", "--command", help="The command that ran the experiment (README)."),
) -> None:
    """Collect an experiment into a small folder: Table IV with the RL vs PSO change in %, learning
    curves, parameters per regime, the final policies (one shared encoder), the PSO results, a README."""
    from vo_rl.evaluation.report import ReportConfig
    from vo_rl.evaluation.report import report as run_report

    cfg = ReportConfig(out=out, evaluation=evaluation, runs=tuple(run), pso=tuple(pso or ()),
                       headroom=tuple(headroom or ()), method=method, baseline=baseline, command=command)
    paths = run_report(cfg)
    print(paths["table.md"].read_text(), end="")
    print(f"{out}: " + ", ".join(sorted(paths)))


@app.command()
def export(
    run_dir: str = typer.Argument(..., help="Run directory written by `vo-rl train`."),
    format: str = typer.Option("onnx", "--format", help="onnx (onnxruntime) or torchscript (torch.jit.load)."),
    out: str = typer.Option(None, "--out", help="Output directory (default: RUN_DIR/export)."),
    image_dtype: str = typer.Option("uint8", "--image-dtype", help="Image input: uint8 (divided by 255 in "
                                    "the graph) or float32 (already in [0, 1])."),
    height: int = typer.Option(None, "--height", min=8, help="Example image height (default: training frames)."),
    width: int = typer.Option(None, "--width", min=8, help="Example image width (default: training frames)."),
) -> None:
    """Export the deterministic policy (encoder + actor + action->parameters) with a JSON spec."""
    from vo_rl.rl.export import export_run

    res = export_run(run_dir, format, out, image_dtype=image_dtype, height=height, width=width)
    print(f"{res['model']} + {res['spec'].name}: max |action - torch| = {res['max_abs_diff']:.2e}, "
          f"parameters {'equal' if res['same_params'] else 'DIFFER'}")
    if not res["same_params"]:
        raise typer.Exit(1)


#: Options of a command that take several values after one flag (`--rates 10 20 40`).
MULTI_VALUE_OPTIONS = {"evaluate": ("--rates", "--s", "--bold-among"),
                       "headroom": ("--rates", "--s", "--reference")}


def expand_multi_value(argv: list[str]) -> list[str]:
    """Rewrite `--rates 10 20` as `--rates 10 --rates 20` for the options in MULTI_VALUE_OPTIONS.

    Click options take one value per flag; the paper-style `--rates 10 20 40 --s 1 3` is turned
    into repeated flags before typer parses it. Values end at the next token starting with `-`.
    """
    if not argv or argv[0] not in MULTI_VALUE_OPTIONS:
        return list(argv)
    names = MULTI_VALUE_OPTIONS[argv[0]]
    out: list[str] = [argv[0]]
    current = None
    for tok in argv[1:]:
        if tok.startswith("-"):
            current = tok if tok in names else None
            out.append(tok)
        elif current is not None and out[-1] != current:
            out += [current, tok]
        else:
            out.append(tok)
    return out


def main() -> None:
    """Console entry point (see :func:`vo_data.cli_app.run_app`)."""
    run_app(app, "vo-rl", expand_multi_value(sys.argv[1:]))


if __name__ == "__main__":
    main()

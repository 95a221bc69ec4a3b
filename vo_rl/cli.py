"""`vo-rl`: the learning side's command line. Each command parses, builds a config, calls one function.

Heavy imports happen inside the commands so that ``--help`` stays instant.
"""

from __future__ import annotations

import sys

import typer

from vo_data.errors import UserError

app = typer.Typer(
    name="vo-rl",
    help="Adaptive KLT frontend: track, reward, train (PPO), baselines, evaluate, export.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        from vo_rl import __version__

        print(f"vo-rl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Run `vo-rl COMMAND --help` for the options of a command."""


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
                               help="Frontend preset YAML (e.g. configs/frontend/euroc.yaml): fixed "
                                    "settings and default parameters (default: OpenVINS defaults)."),
    runtime_model: str = typer.Option(None, "--runtime-model",
                                      help="Runtime-model YAML with a runtime_model: section (e.g. from "
                                           "`vo-rl calibrate-runtime`) (default: the paper's Table II)."),
    frames: int = typer.Option(None, "--frames", min=1, help="Only the first N frames (default: all)."),
    json_out: str = typer.Option(None, "--json", help="Write JSON Lines, one record per frontend update."),
    plot_out: str = typer.Option(None, "--plot", help="Write a PNG of features, EPE and runtime over time."),
) -> None:
    """Run the frontend over one trajectory at fixed parameters and print the paper's Table IV columns."""
    from dataclasses import replace

    from rich.console import Console

    from vo_data.config import check_choice, load_yaml_config
    from vo_data.regimes import Regime
    from vo_rl.frontend.config import FrontendConfig, FrontendParams, load_frontend_preset
    from vo_rl.reward import RewardConfig
    from vo_rl.runtime_model import RuntimeModelConfig
    from vo_rl.track import run_track, summary_table

    check_choice("--regime", regime, [r.value for r in Regime])
    if preset is not None:
        fcfg, params = load_frontend_preset(preset)
    else:
        fcfg, params = FrontendConfig(), FrontendParams()
    given = {k: v for k, v in (("fast_threshold", fast_threshold), ("patch_size", patch_size),
                               ("ransac_px", ransac_px)) if v is not None}
    params = replace(params, **given)
    rcfg = RewardConfig(s=s)
    mcfg = (load_yaml_config(RuntimeModelConfig, runtime_model, "runtime_model")
            if runtime_model is not None else RuntimeModelConfig())
    err = Console(stderr=True)
    res = run_track(store, trajectory, Regime(regime), params, fcfg, rcfg, mcfg, max_frames=frames,
                    json_out=json_out, plot_out=plot_out, notice=lambda m: err.print(m, style="yellow"))
    title = (f"{trajectory} [{res.source}] {res.rate_hz:g} Hz, s = {s:g}: FAST {params.fast_threshold}, "
             f"patch {params.patch_size} px, RANSAC {params.ransac_px:g} px")
    Console().print(summary_table(res.summary, title))
    for path, what in ((json_out, "records"), (plot_out, "figure")):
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
    preset: str = typer.Option(None, "--preset", help="Frontend preset YAML (default: OpenVINS defaults)."),
) -> None:
    """Fit the paper's runtime model (Table II) to frontend timings measured on this machine."""
    from rich.console import Console

    from vo_rl.calibrate import CalibrationConfig, calibrate_runtime as run, report_tables
    from vo_rl.frontend.config import FrontendConfig, load_frontend_preset

    fcfg = load_frontend_preset(preset)[0] if preset is not None else FrontendConfig()
    cfg = CalibrationConfig(frames=frames, settings=settings, seed=seed, beta0=beta0)
    cal = run(store, fcfg, cfg, out=out)
    con = Console()
    for t in report_tables(cal):
        con.print(t)
    con.print(f"saved {out} ({cal.total.n_samples} updates; timings share the CPU with whatever "
              "else runs)")


def main() -> None:
    """Console entry point: user mistakes become one line on stderr and exit code 2."""
    try:
        app()
    except UserError as e:
        print(f"vo-rl: error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print("vo-rl: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()

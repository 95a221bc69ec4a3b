"""`vo-data`: the dataset pipeline's command line. Each command parses, builds a config, calls one stage.

Heavy imports happen inside the commands so that ``--help`` stays instant.
"""

from __future__ import annotations

import typer

from vo_data import __version__
from vo_data.cli_app import make_app, run_app
from vo_data.errors import UserError

app = make_app("vo-data", "TartanAirV2-layout trajectories -> chunked Zarr stores -> 20/40 Hz re-renders -> regime streams.", __version__)


@app.command()
def convert(
    raw_root: str = typer.Argument(..., help="Raw TartanAirV2 data: a root of environments, one "
                                   "environment, one Data_* folder or one trajectory folder."),
    store: str = typer.Argument(..., help="Output Zarr v3 store: a local path or a URL zarr accepts "
                                "(s3://..., memory://...). An existing store is resumed."),
    workers: int = typer.Option(1, "--workers", min=1, help="Local dask worker processes "
                                "(1: run in this process, no dask)."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of a running dask scheduler "
                                  "(tcp://host:8786) to use instead of a local cluster."),
    intrinsics: str = typer.Option(None, "--intrinsics", help="fx,fy,cx,cy in pixels (default: the "
                                   "90-degree TartanAir pinhole, fx = fy = W/2, cx = (W-1)/2, cy = (H-1)/2)."),
    rate_hz: float = typer.Option(10.0, "--rate-hz", help="Frame rate of the raw data, Hz."),
    chunk_frames: int = typer.Option(8, "--chunk-frames", help="Frames per chunk of the image arrays."),
    camera: str = typer.Option("lcam_front", "--camera", help="Raw camera id to read."),
) -> None:
    """Stream every raw trajectory under RAW_ROOT into one chunked Zarr store (resumable)."""
    from vo_data.stages.convert import ConvertConfig, convert as run_convert

    values = None
    if intrinsics is not None:
        try:
            values = tuple(float(v) for v in intrinsics.split(","))
        except ValueError:
            raise UserError(f"--intrinsics {intrinsics!r}: expected four numbers fx,fy,cx,cy") from None
        if len(values) != 4:
            raise UserError(f"--intrinsics {intrinsics!r}: {len(values)} values; expected four: fx,fy,cx,cy")
    cfg = ConvertConfig(rate_hz=rate_hz, intrinsics=values, chunk_frames=chunk_frames, camera=camera)
    report = run_convert(raw_root, store, cfg, workers=workers, scheduler=scheduler)
    report.print_summary(store)
    if report.failures:
        raise typer.Exit(UserError.exit_code)


@app.command()
def info(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL)."),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON instead of tables."),
) -> None:
    """Summarise a store: trajectories, frames, rate, sizes, bytes on disk, compression, completeness."""
    import json

    from vo_data.inspect import print_summary, store_summary

    summary = store_summary(store)
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print_summary(summary)


@app.command()
def validate(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL)."),
) -> None:
    """Re-check every trajectory: shapes, dtypes, finite values, K, stamps, completeness.

    Prints one line per fault and exits 1 when there is any (2 when STORE is not a store).
    """
    from vo_data.inspect import validate_store

    faults = validate_store(store)
    for f in faults:
        print(f"fault: {f}")
    if faults:
        raise typer.Exit(1)
    print(f"{store}: valid")


@app.command()
def augment(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL), 10 Hz or upsampled; "
                                "streams are added to every complete trajectory in place."),
    regime: str = typer.Option("all", "--regime", help="Stream to build: nominal, blur, blur_noise "
                               "or all."),
    exposure_ms: float = typer.Option(12.5, "--exposure-ms", help="Exposure time in ms, centred on "
                                      "each frame (12.5 = a 180-degree shutter at 40 Hz; 0 = no blur)."),
    noise_sigma: float = typer.Option(0.0125, "--noise-sigma", help="Std of the Gaussian noise on "
                                      "linear intensity in [0, 1] (blur_noise)."),
    gamma: float = typer.Option(2.2, "--gamma", help="Encoding gamma of the 8-bit images (blur and noise "
                                "are computed in linear intensity)."),
    seed: int = typer.Option(0, "--seed", help="Noise seed; a frame's noise depends only on (seed, "
                             "trajectory, frame index)."),
    interpolation: str = typer.Option("linear", "--interpolation", help="How the blur's taps sample "
                                      "the frame: linear (bilinear), or cubic (sharper, about 2x the "
                                      "blur's time; docs/augment.md)."),
    force: bool = typer.Option(False, "--force", help="Rebuild streams already complete with other "
                               "parameters (default: refuse)."),
    workers: int = typer.Option(1, "--workers", help="Local dask worker processes "
                                "(1: run in this process, no dask)."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of a running dask scheduler "
                                  "(tcp://host:8786) to use instead of a local cluster."),
) -> None:
    """Add the regime streams images/{nominal,blur,blur_noise} to every complete trajectory.

    Resumable: streams complete with the same parameters are skipped, unfinished ones are rebuilt
    with the same bytes.
    """
    from vo_data.stages.augment import AugmentConfig, augment as run_augment, parse_regimes

    cfg = AugmentConfig(regimes=parse_regimes(regime), exposure_ms=exposure_ms,
                        noise_sigma=noise_sigma, gamma=gamma, seed=seed, interpolation=interpolation)
    report = run_augment(store, cfg, force=force, workers=workers, scheduler=scheduler)
    report.print_summary(store)
    if report.failures:
        raise typer.Exit(UserError.exit_code)


@app.command()
def synth(
    out_root: str = typer.Argument(..., help="Output raw root; trajectories land in "
                                   "OUT_ROOT/<env>/Data_easy/P000, P001, ..."),
    env: str = typer.Option("Fixture", "--env", help="Environment folder name (also part of the seed)."),
    trajectories: int = typer.Option(2, "--trajectories", help="Number of trajectories P000..P<N-1>."),
    frames: int = typer.Option(40, "--frames", help="Frames per trajectory (>= 2)."),
    size: int = typer.Option(128, "--size", help="Square image size in px (640 = TartanAirV2; "
                             "fx = fy = size/2, cx = cy = (size-1)/2)."),
    rate_hz: float = typer.Option(10.0, "--rate-hz", help="Frame rate: frame i is rendered at "
                                  "i / rate_hz seconds along the trajectory."),
    seed: int = typer.Option(0, "--seed", help="Seed; trajectory i of ENV is drawn from (seed, env, i). "
                             "Same seed, same bytes."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing trajectories written "
                                   "with other parameters (default: refuse; identical ones are skipped)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Render fixture scenes (textured room + boxes) as raw trajectories in the TartanAirV2 layout.

    Per trajectory: RGB, float32-in-RGBA depth and uint16 flow PNGs (mask codes), an NED pose file.

    Each trajectory is written atomically; ones already written with the same parameters are skipped.
    """
    from vo_data.synth.writer import SynthConfig, write_synth

    cfg = SynthConfig(env=env, trajectories=trajectories, frames=frames, size=size, rate_hz=rate_hz,
                      seed=seed, overwrite=overwrite)
    report = write_synth(out_root, cfg, progress=not quiet)
    print(f"{out_root}: {len(report.written)} trajectories written, {len(report.skipped)} already "
          f"complete (env {env}, {frames} frames, {size}x{size} px, {rate_hz:g} Hz, seed {seed})")


@app.command()
def upsample(
    in_store: str = typer.Argument(..., help="Source vo-adapt store (path or URL), e.g. the 10 Hz "
                                   "store written by `vo-data convert`."),
    out_store: str = typer.Argument(..., help="Output store (path or URL) for the re-rendered "
                                    "trajectories, same keys and layout. An existing one is resumed."),
    rate_hz: float = typer.Option(40.0, "--rate-hz", help="Output frame rate in Hz, at least the "
                                  "source rate (equal reproduces the source; need not be a multiple)."),
    trajectory: list[str] = typer.Option(None, "--trajectory", help="Only this trajectory key "
                                         "(env/difficulty/name); repeatable. Default: all."),
    workers: int = typer.Option(1, "--workers", min=1, help="Local dask worker processes "
                                "(1: run in this process, no dask)."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of a running dask scheduler "
                                  "(tcp://host:8786) to use instead of a local cluster."),
) -> None:
    """Re-render every complete trajectory of IN_STORE at --rate-hz into OUT_STORE (resumable).

    Poses: cubic-spline translation, slerp rotation. Images: both neighbouring source frames
    depth-warped to the new pose and blended; pixels neither source sees are filled and marked in
    `valid`. Depth and flow are re-derived; frames at source stamps are the source's bytes.
    """
    from vo_data.stages.upsample import UpsampleConfig, upsample as run_upsample

    cfg = UpsampleConfig(rate_hz=rate_hz)
    report = run_upsample(in_store, out_store, cfg, trajectories=trajectory or None,
                          workers=workers, scheduler=scheduler)
    report.print_summary(out_store, f" to {rate_hz:g} Hz")
    if report.failures:
        raise typer.Exit(UserError.exit_code)


def main() -> None:
    """Console entry point (see :func:`vo_data.cli_app.run_app`)."""
    run_app(app, "vo-data")


if __name__ == "__main__":
    main()

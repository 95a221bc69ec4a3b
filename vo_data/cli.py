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
    raw_root: str = typer.Argument(..., help="Raw data: TartanAirV2 (a root of environments, one "
                                   "environment, one Data_* folder or one trajectory folder), "
                                   "EuRoC / TUM-VI / UZH-FPV sequences (one sequence folder or a folder "
                                   "of them), detected from the files; or an HDF5 file written by "
                                   "`vo-data export` (or in its layout)."),
    store: str = typer.Argument(..., help="Output Zarr v3 store: a local path or a URL zarr accepts "
                                "(s3://..., memory://...). An existing store is resumed. A local "
                                "store is locked while written (a second writer is refused); URL "
                                "stores cannot be locked: run one writer at a time on them."),
    workers: int = typer.Option(1, "--workers", min=1, help="Local dask worker processes "
                                "(1: run in this process, no dask)."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of a running dask scheduler "
                                  "(tcp://host:8786) to use instead of a local cluster."),
    intrinsics: str = typer.Option(None, "--intrinsics", help="fx,fy,cx,cy in pixels (default: the "
                                   "90-degree TartanAir pinhole, fx = fy = W/2, cx = (W-1)/2, cy = (H-1)/2)."),
    rate_hz: float = typer.Option(None, "--rate-hz", help="Frame rate of the raw data, Hz "
                                  "[default: 10]."),
    chunk_frames: int = typer.Option(8, "--chunk-frames", help="Frames per chunk of the image arrays."),
    camera: str = typer.Option(None, "--camera", help="Raw camera id to read (default lcam_front "
                               "for TartanAirV2, cam0 for the real datasets)."),
    fmt: str = typer.Option(None, "--format", help="Raw format: tartanair, euroc, tumvi or uzhfpv "
                            "(default: detected from the folder)."),
    calib: str = typer.Option(None, "--calib", help="Real datasets: a Kalibr camchain(-imucam) yaml "
                              "or ASL sensor.yaml to use instead of the sequence's own calibration."),
) -> None:
    """Stream every raw trajectory or sequence under RAW_ROOT into one chunked Zarr store (resumable).

    Real sequences (EuRoC, TUM-VI, UZH-FPV) get grey images/nominal, int64 stamps, the camera
    model, the IMU and the ground truth at its own stamps (docs/real_datasets.md). RAW_ROOT may
    also be an HDF5 file (`vo-data export`): its trajectories are read back into the store, array
    for array, checked like `vo-data validate` before each is marked complete.
    """
    from pathlib import Path

    options = {"--intrinsics": intrinsics, "--rate-hz": rate_hz, "--camera": camera, "--format": fmt,
               "--calib": calib}
    run = dict(chunk_frames=chunk_frames, workers=workers, scheduler=scheduler)
    if Path(raw_root).is_file():
        report = _convert_h5(raw_root, store, options, **run)
    elif _is_real(raw_root, fmt):
        report = _convert_real(raw_root, store, options, **run)
    else:
        report = _convert_tartanair(raw_root, store, options, **run)
    report.print_summary(store)
    if report.failures:
        raise typer.Exit(UserError.exit_code)


def _convert_h5(raw_root: str, store: str, options: dict, **run):
    from vo_data.stages.import_h5 import ImportConfig, import_h5

    given = [o for o, v in options.items() if v is not None]
    if given:
        raise UserError(f"{raw_root}: {', '.join(given)} apply to raw folders only; expected none "
                        "with an HDF5 file (it carries its own K, rate and camera)")
    return import_h5(raw_root, store, ImportConfig(chunk_frames=run.pop("chunk_frames")), **run)


def _is_real(raw_root: str, fmt: str | None) -> bool:
    """Whether RAW_ROOT is EuRoC / TUM-VI / UZH-FPV data (named by --format, else detected)."""
    from pathlib import Path

    from vo_data.config import check_choice

    if fmt is not None:
        check_choice("--format", fmt, ("tartanair", "euroc", "tumvi", "uzhfpv"))
        return fmt != "tartanair"
    if not Path(raw_root).is_dir():
        return False
    from vo_data.datasets.readers import discover_sequences

    try:
        return bool(discover_sequences(Path(raw_root)))
    except UserError:
        return False


def _convert_real(raw_root: str, store: str, options: dict, **run):
    from vo_data.stages.convert_real import RealConvertConfig, convert_real

    if options["--intrinsics"] is not None or options["--rate-hz"] is not None:
        raise UserError("--intrinsics/--rate-hz: the real datasets take both from their files; "
                        "expected them only with TartanAirV2 data")
    rcfg = RealConvertConfig(format=options["--format"], calib=options["--calib"],
                             camera=options["--camera"] or "cam0", chunk_frames=run.pop("chunk_frames"))
    return convert_real(raw_root, store, rcfg, **run)


def _convert_tartanair(raw_root: str, store: str, options: dict, **run):
    from vo_data.stages.convert import ConvertConfig, convert as run_convert

    if options["--calib"] is not None:
        raise UserError("--calib: only for EuRoC / TUM-VI / UZH-FPV sequences")
    intrinsics, rate_hz, camera = options["--intrinsics"], options["--rate-hz"], options["--camera"]
    values = None
    if intrinsics is not None:
        try:
            values = tuple(float(v) for v in intrinsics.split(","))
        except ValueError:
            raise UserError(f"--intrinsics {intrinsics!r}: expected four numbers fx,fy,cx,cy") from None
        if len(values) != 4:
            raise UserError(f"--intrinsics {intrinsics!r}: {len(values)} values; expected four: fx,fy,cx,cy")
    cfg = ConvertConfig(rate_hz=10.0 if rate_hz is None else rate_hz, intrinsics=values,
                        chunk_frames=run.pop("chunk_frames"),
                        camera="lcam_front" if camera is None else camera)
    return run_convert(raw_root, store, cfg, **run)


@app.command()
def info(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL)."),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON instead of tables."),
) -> None:
    """Summarise a store: trajectories, frames, rate, sizes, bytes on disk, compression, completeness."""
    import json

    from vo_data.report import print_summary, store_summary

    summary = store_summary(store)
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print_summary(summary)


@app.command()
def validate(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL)."),
    quick: bool = typer.Option(False, "--quick", help="Metadata and chunk presence only: decode no "
                               "chunk (seconds instead of a full read of the store)."),
) -> None:
    """Re-check every trajectory: shapes, dtypes, finite values, K, stamps, completeness, and
    every chunk: stored, decodable, its crc32c checksum intact (schema 2 stores).

    Prints one line per fault and exits 1 when there is any (2 when STORE is not a store).
    """
    from vo_data import store as vstore
    from vo_data.report import validate_store

    faults = validate_store(store, quick=quick)
    for f in faults:
        print(f"fault: {f}")
    if faults:
        raise typer.Exit(1)
    if vstore.schema_version(vstore.open_store(store)) < 2:
        print(f"note: {store}: schema_version 1: chunks carry no checksums, so flipped bits are found "
              "only where a codec fails; convert again for checksummed chunks")
    what = "metadata and chunk presence" if quick else "every chunk decoded"
    print(f"{store}: valid ({what})")


@app.command()
def augment(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL), 10 Hz or upsampled; "
                                "streams are added to every complete trajectory in place. A local "
                                "store is locked while written (a second writer is refused); URL "
                                "stores cannot be locked: run one writer at a time on them."),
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
    interpolation: str = typer.Option(None, "--interpolation", help="How the blur's taps sample "
                                      "the frame: cubic [default] or linear (bilinear: about half the "
                                      "blur's time, 3-5 dB less accurate at 12.5 ms; docs/augment.md)."),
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
                        noise_sigma=noise_sigma, gamma=gamma, seed=seed,
                        **({} if interpolation is None else {"interpolation": interpolation}))
    report = run_augment(store, cfg, force=force, workers=workers, scheduler=scheduler)
    report.print_summary(store)
    if report.failures:
        raise typer.Exit(UserError.exit_code)


@app.command()
def synth(
    out_root: str = typer.Argument(..., help="Output raw root; trajectories land in "
                                   "OUT_ROOT/<env>/Data_easy/P000, P001, ... (Data_hard with "
                                   "--difficulty hard). Locked while written (a second `synth` "
                                   "into it is refused)."),
    env: str = typer.Option("Fixture", "--env", help="Environment folder name (also part of the seed)."),
    trajectories: int = typer.Option(2, "--trajectories", help="Number of trajectories P000..P<N-1>."),
    frames: int = typer.Option(40, "--frames", help="Frames per trajectory (>= 2)."),
    size: int = typer.Option(128, "--size", help="Square image size in px (640 = TartanAirV2; "
                             "fx = fy = size/2, cx = cy = (size-1)/2)."),
    rate_hz: float = typer.Option(10.0, "--rate-hz", help="Frame rate: frame i is rendered at "
                                  "i / rate_hz seconds along the trajectory."),
    seed: int = typer.Option(0, "--seed", help="Seed; trajectory i of ENV is drawn from (seed, env, i). "
                             "Same seed, same bytes."),
    difficulty: str = typer.Option("easy", "--difficulty", help="easy: rooms of textured photos at "
                                   "walking pace (Data_easy); hard: corridors, halls, clutter, "
                                   "low-contrast, textureless and repetitive surfaces, dim light, fast "
                                   "drone-like manoeuvres (Data_hard; see docs/fixtures.md)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing trajectories written "
                                   "with other parameters (default: refuse; identical ones are skipped)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    fmt: str = typer.Option("tartanair", "--format", help="Layout: tartanair, or euroc / tumvi / "
                            "uzhfpv (the dataset's camera model, resolution, rates, IMU and exact files; "
                            "--size/--rate-hz/--env/--frames do not apply)."),
    sequences: int = typer.Option(1, "--sequences", help="euroc/tumvi/uzhfpv: number of sequences."),
    duration_s: float = typer.Option(3.0, "--duration-s", help="euroc/tumvi/uzhfpv: seconds per sequence."),
    imu_noise: bool = typer.Option(True, "--imu-noise/--no-imu-noise", help="euroc/tumvi/uzhfpv: IMU "
                                   "white noise and bias random walk at the dataset's densities."),
    blank: str = typer.Option(None, "--blank", help="euroc/tumvi/uzhfpv: START:END seconds of flat grey "
                              "(textureless) frames, e.g. 10:11.5."),
    rest_s: float = typer.Option(0.0, "--rest-s", help="euroc/tumvi/uzhfpv: seconds standing still at "
                                 "the start (then a smooth 1 s ramp onto the trajectory)."),
) -> None:
    """Render fixture scenes (textured room + boxes) as raw trajectories in the TartanAirV2 layout,
    or as EuRoC / TUM-VI / UZH-FPV sequences (--format).

    TartanAirV2: per trajectory RGB, float32-in-RGBA depth and uint16 flow PNGs (mask codes), an
    NED pose file. Real layouts: grey images through the dataset's distorted camera, a synthetic
    IMU consistent with the trajectory, ground truth at the mocap rate (docs/real_datasets.md).

    Each trajectory is written atomically; ones already written with the same parameters are skipped.
    """
    from vo_data.config import check_choice

    check_choice("--format", fmt, ("tartanair", "euroc", "tumvi", "uzhfpv"))
    if fmt != "tartanair":
        if difficulty not in ("easy", "Data_easy"):
            raise UserError(f"--difficulty {difficulty}: only for --format tartanair (the {fmt} "
                            "sequences have one kind of scene)")
        from vo_data.synth.datasets import DatasetSynthConfig, write_dataset_synth

        window = None
        if blank is not None:
            try:
                a, b = (float(x) for x in blank.split(":"))
            except ValueError:
                raise UserError(f"--blank {blank!r}: expected START:END seconds, e.g. 10:11.5") from None
            window = (a, b)
        dcfg = DatasetSynthConfig(format=fmt, sequences=sequences, duration_s=duration_s, seed=seed,
                                  imu_noise=imu_noise, blank_s=window, rest_s=rest_s, overwrite=overwrite)
        report = write_dataset_synth(out_root, dcfg, progress=not quiet)
        print(f"{out_root}: {len(report.written)} {fmt} sequences written, {len(report.skipped)} already "
              f"complete ({duration_s:g} s each, seed {seed})")
        return
    from vo_data.synth.writer import SynthConfig, write_synth

    cfg = SynthConfig(env=env, trajectories=trajectories, frames=frames, size=size, rate_hz=rate_hz,
                      seed=seed, difficulty=difficulty, overwrite=overwrite)
    report = write_synth(out_root, cfg, progress=not quiet)
    print(f"{out_root}: {len(report.written)} trajectories written, {len(report.skipped)} already "
          f"complete (env {env}/{cfg.difficulty}, {frames} frames, {size}x{size} px, {rate_hz:g} Hz, "
          f"seed {seed})")


@app.command()
def upsample(
    in_store: str = typer.Argument(..., help="Source vo-adapt store (path or URL), e.g. the 10 Hz "
                                   "store written by `vo-data convert`."),
    out_store: str = typer.Argument(..., help="Output store (path or URL) for the re-rendered "
                                    "trajectories, same keys and layout. An existing one is resumed. "
                                    "A local store is locked while written (a second writer is "
                                    "refused); URL stores cannot be locked: run one writer at a time."),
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


@app.command()
def export(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL)."),
    out: str = typer.Argument(..., help="HDF5 file to write (one file; written under a temporary "
                              "name and renamed when whole)."),
    trajectory: list[str] = typer.Option(None, "--trajectory", help="Only this trajectory key "
                                         "(env/difficulty/name); repeatable. Default: every complete one."),
    arrays: list[str] = typer.Option(None, "--arrays", help="Only these arrays: names or groups "
                                     "(rgb, depth_m, images, images/blur, ...); repeatable or "
                                     "comma-separated. Default: every complete array."),
    compression: str = typer.Option("auto", "--compression", help="HDF5 filter: auto (measured "
                                    "per array, docs/hdf5.md), none, lzf or gzip-0..9, each "
                                    "optionally prefixed shuffle+."),
    chunk_frames: int = typer.Option(1, "--chunk-frames", help="Frames per HDF5 chunk of the image "
                                     "datasets (1: a reader decodes only the frames it reads)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT that is not "
                                   "this same export (default: refuse; the same export is skipped)."),
    threads: int = typer.Option(0, "--threads", help="Compression threads (0: one per core). The "
                                "file's bytes do not depend on it."),
) -> None:
    """Write trajectories of STORE to one HDF5 file whose groups mirror the store (h5py, gzip/lzf).

    Read it back with `vo-data convert OUT STORE`; read it with plain h5py as in docs/hdf5.md.
    """
    from vo_data.stages.export import ExportConfig, export as run_export

    names = tuple(a.strip() for spec in (arrays or []) for a in spec.split(",") if a.strip())
    cfg = ExportConfig(arrays=names, compression=compression, chunk_frames=chunk_frames)
    report = run_export(store, out, cfg, trajectories=trajectory or None, overwrite=overwrite,
                        threads=threads)
    report.print_summary(out)
    if report.failures:
        raise typer.Exit(UserError.exit_code)


@app.command()
def preview(
    store: str = typer.Argument(..., help="A vo-adapt Zarr store (path or URL), any kind: converted, "
                                "upsampled, augmented, imported."),
    trajectory: str = typer.Option(None, "--trajectory", help="Trajectory key env/difficulty/name "
                                   "(default: the first complete one)."),
    frames: str = typer.Option(None, "--frames", help="Frame indices, comma-separated (negative: from "
                               "the end), e.g. 0,10,20. Default: 4 evenly spaced frames."),
    out: str = typer.Option("sheet.png", "--out", help="PNG file to write."),
    panel_px: int = typer.Option(240, "--panel-px", help="Width of each panel in pixels."),
) -> None:
    """Draw a contact sheet: per frame RGB, depth, flow, flow mask, valid and every regime stream.

    Depth has a metre scale, flow the HSV colour wheel as legend, mask codes a legend; each row is
    labelled with frame index, time stamp and source or re-rendered (docs/preview.md).
    """
    from vo_data.preview import preview as draw

    sheet = draw(store, trajectory, out, frames=frames, panel_px=panel_px)
    print(f"{sheet.path}: {sheet.width}x{sheet.height} px, frames {sheet.frames}, columns "
          f"{', '.join(sheet.columns)}")


def main() -> None:
    """Console entry point (see :func:`vo_data.cli_app.run_app`)."""
    run_app(app, "vo-data")


if __name__ == "__main__":
    main()

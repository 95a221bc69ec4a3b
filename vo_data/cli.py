"""`vo-data`: the dataset pipeline's command line. Each command parses, builds a config, calls one stage.

Heavy imports happen inside the commands so that ``--help`` stays instant.
"""

from __future__ import annotations

import sys

import typer

from vo_data.errors import UserError

app = typer.Typer(
    name="vo-data",
    help="TartanAirV2-layout trajectories -> chunked Zarr stores -> 20/40 Hz re-renders -> regime streams.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        from vo_data import __version__

        print(f"vo-data {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Run `vo-data COMMAND --help` for the options of a command."""


def main() -> None:
    """Console entry point: user mistakes become one line on stderr and exit code 2."""
    try:
        app()
    except UserError as e:
        print(f"vo-data: error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print("vo-data: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()

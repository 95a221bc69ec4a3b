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

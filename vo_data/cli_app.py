"""What both command lines (`vo-data`, `vo-rl`) share: the typer app and the error boundary.

:func:`run_app` is the one place where a :class:`~vo_data.errors.UserError` becomes a single
``<name>: error: ...`` line on stderr and exit code 2 (never a traceback for a user mistake).
"""

from __future__ import annotations

import sys
from typing import Sequence

import typer

from vo_data.errors import UserError


def make_app(name: str, help: str, version: str) -> typer.Typer:
    """A typer app with ``--version`` and the house settings (no completion, no pretty tracebacks)."""
    app = typer.Typer(name=name, help=help, no_args_is_help=True, add_completion=False,
                      pretty_exceptions_enable=False)

    def _version(value: bool) -> None:
        if value:
            print(f"{name} {version}")
            raise typer.Exit()

    @app.callback()
    def _root(
        version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                     help="Print the version and exit."),
    ) -> None:
        pass

    _root.__doc__ = f"Run `{name} COMMAND --help` for the options of a command."
    return app


def run_app(app: typer.Typer, name: str, args: Sequence[str] | None = None) -> None:
    """Console entry point: user mistakes become one line on stderr and exit code 2."""
    try:
        app(args=list(sys.argv[1:] if args is None else args))
    except UserError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        sys.exit(130)

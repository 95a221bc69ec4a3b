"""The one exception type for user mistakes (bad input files, bad options, bad configs).

Every CLI catches :class:`UserError` and prints its message as one line with a non-zero exit,
never a traceback. Messages name the file, key or value and say what was expected.
"""

from __future__ import annotations


class UserError(Exception):
    """A mistake in what the user gave us: the message is shown as one line, exit code 2."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


def expect(condition: bool, message: str) -> None:
    """Raise :class:`UserError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise UserError(message)

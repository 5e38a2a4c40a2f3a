"""The one error type for bad input: :class:`InputError` (a ValueError whose message names the file, field and what was expected)."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: the message names the file, the field and what was expected.

    The CLI prints it as a one-line error (never a traceback).
    """

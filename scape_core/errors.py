"""The one error type for bad input: :class:`InputError` (a ValueError whose message names the file, field and what was expected)."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: the message names the file, the field and what was expected.

    The CLI prints it as a one-line error (never a traceback): control characters in the message
    (a key or value read from a file may hold a newline) are escaped.
    """

    def __init__(self, message: object = "", *args: object) -> None:
        text = str(message)
        if not text.isprintable():
            text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
        super().__init__(text, *args)

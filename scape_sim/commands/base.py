"""The ``scape`` application object and the decorator that registers a command on it.

Every command turns :class:`scape_core.errors.InputError` (and the config validation
errors, which subclass it) into a one-line ``error: ...`` message and exit code 2,
never a traceback.
"""

from __future__ import annotations

import functools
import logging
import sys
from typing import Callable

import typer

from scape_core.errors import InputError

app = typer.Typer(
    name="scape",
    help="scape-testbed: a simulated whole-body scanner and the SCAPE method end to end.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def friendly_errors(fn: Callable) -> Callable:
    """Decorator: print InputError as one line on stderr and exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(code=2) from None
        except KeyboardInterrupt:
            typer.echo("interrupted: finished stages are kept; rerun the same command to resume", err=True)
            raise typer.Exit(code=130) from None

    return wrapper


def command(name: str, **kwargs) -> Callable:
    """Register ``fn`` as ``scape NAME`` with friendly errors."""

    def deco(fn: Callable) -> Callable:
        app.command(name, **kwargs)(friendly_errors(fn))
        return fn

    return deco


@app.callback()
def main_options(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )

"""The ``scape`` application object and the decorator that registers a command on it.

Every command turns :class:`scape_core.errors.InputError` (and the config validation
errors, which subclass it) into a one-line ``error: ...`` message and exit code 2,
never a traceback. Ctrl-C (SIGINT) and SIGTERM stop a command the same way: every file is
written atomically, so nothing is left half-written, and one line says what a rerun does
(exit 130 and 143). Commands that resume (``run``, ``register``) say so; the others start again.
"""

from __future__ import annotations

import functools
import logging
import signal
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


#: what a rerun of an interrupted command does, for commands that do not resume
RESTARTS = "no file was left half-written; rerun the command to start again"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread where Ctrl-C would raise KeyboardInterrupt, so that the
    same clean-up runs (temporary files removed, finished stages kept)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def check_seed(flag: str, seed: int) -> int:
    """InputError unless ``seed`` is an integer from 0 to 2**63 - 1 (what numpy's generators take)."""
    from scape_core.validate import check_count

    return check_count(flag, seed, 0, 2**63 - 1)


def friendly_errors(fn: Callable, on_interrupt: str = RESTARTS) -> Callable:
    """Decorator: print InputError as one line on stderr and exit 2; on Ctrl-C or SIGTERM print
    ``on_interrupt`` (what a rerun does) and exit 130 or 143."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            old = signal.signal(signal.SIGTERM, _raise_terminated)
        except ValueError:  # not the main thread: leave SIGTERM alone
            old = None
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(code=2) from None
        except KeyboardInterrupt as exc:
            term = isinstance(exc, Terminated)
            typer.echo(f"{'terminated (SIGTERM)' if term else 'interrupted'}: {on_interrupt}", err=True)
            raise typer.Exit(code=143 if term else 130) from None
        finally:
            if old is not None:
                signal.signal(signal.SIGTERM, old)

    return wrapper


def command(name: str, on_interrupt: str = RESTARTS, **kwargs) -> Callable:
    """Register ``fn`` as ``scape NAME`` with friendly errors; ``on_interrupt`` says what a rerun
    after Ctrl-C or SIGTERM does (default: starts again)."""

    def deco(fn: Callable) -> Callable:
        app.command(name, **kwargs)(friendly_errors(fn, on_interrupt))
        return fn

    return deco


@app.callback()
def main_options(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars or progress lines, and only "
                               "warnings from the log (results and errors are still printed)."),
) -> None:
    """Progress of long commands goes to stderr: a bar on a terminal, else a plain line every few
    seconds and one at the end of each task (scape_sim.progress); ``--quiet`` switches it off."""
    from scape_sim.progress import SETTINGS, StderrHandler

    SETTINGS.quiet = quiet
    handler = StderrHandler()         # sys.stderr at each record: above a live progress bar
    if quiet and not verbose:
        handler.setLevel(logging.WARNING)   # also when `scape run` raises the log to INFO for run.log
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        handlers=[handler],
    )

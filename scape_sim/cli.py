"""The ``scape`` command line.

Every command turns :class:`scape_core.io.InputError` (and the config validation
errors, which subclass it) into a one-line ``error: ...`` message and exit code 2,
never a traceback. Commands are registered at the bottom of this module.
"""

from __future__ import annotations

import functools
import logging
import sys
from typing import Callable

import typer

from scape_core.io import InputError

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
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )


# --- command modules register themselves on import (one line each) ---------------
from scape_sim.commands import subjects as _subjects_cmd  # noqa: E402,F401
from scape_sim.commands import run as _run_cmd  # noqa: E402,F401
from scape_sim.commands import mocap as _mocap_cmd  # noqa: E402,F401
from scape_sim.commands import check as _check_cmd  # noqa: E402,F401
from scape_sim.commands import scan as _scan_cmd  # noqa: E402,F401
from scape_sim.commands import pose_model as _pose_model_cmd  # noqa: E402,F401
from scape_sim.commands import template as _template_cmd  # noqa: E402,F401
from scape_sim.commands import register as _register_cmd  # noqa: E402,F401
from scape_sim.commands import completion as _completion_cmd  # noqa: E402,F401
from scape_sim.commands import animate as _animate_cmd  # noqa: E402,F401


def main() -> None:  # pragma: no cover - console entry point
    app()

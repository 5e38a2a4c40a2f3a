"""``scape check``: a run's metrics against accuracy thresholds (by default the quickstart
scenario's, shipped in the package as ``scape_sim/thresholds/quickstart.toml``).

Exit 0 when every figure is within its bounds, 1 naming every figure that moved (or is
missing, or not a number), 2 with a one-line error for unreadable or malformed input.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import IO

import typer

from scape_core.errors import InputError
from scape_sim.commands.base import command
from scape_sim.regression import QUICKSTART_THRESHOLDS as DEFAULT


def metrics_file(path: Path) -> Path:
    """The metrics.json that ``path`` names: the file itself, or the one in a run directory.

    InputError when ``path`` is a folder without a metrics.json."""
    if not path.is_dir():
        return path
    f = path / "metrics.json"
    if not f.exists():
        raise InputError(f"{f}: file not found; {path} is a folder without a metrics.json "
                         f"(expected a run directory or its metrics.json)")
    return f


def writes_onto(path: Path, stream: IO | None = None) -> bool:
    """True when ``stream`` (standard output by default) is the file ``path``, as in
    ``scape check ... --suggest > path``: the shell has emptied it before scape reads it."""
    stream = sys.stdout if stream is None else stream
    try:
        out, st = os.fstat(stream.fileno()), os.stat(path)
    except (OSError, ValueError, AttributeError):  # not a real file (CliRunner, a pipe), or no path
        return False
    return (out.st_dev, out.st_ino) == (st.st_dev, st.st_ino)


@command("check")
def check(
    metrics: list[Path] = typer.Argument(..., help="A run's metrics.json (or the run directory holding it); with "
                                         "--suggest, one or more runs (their spread widens the bounds)."),
    thresholds: Path = typer.Option(DEFAULT, "--thresholds", help="Thresholds TOML (STAGE.FIGURE -> min/max); default: the "
                                    "quickstart scenario's, shipped as scape_sim/thresholds/quickstart.toml."),
    suggest: bool = typer.Option(False, "--suggest", help="Print a thresholds file with every bound re-derived "
                                                          "from these runs by the documented rule."),
) -> None:
    """Check accuracy figures against thresholds; exit 1 naming every figure that moved."""
    from scape_core.io.files import read_json
    from scape_sim import regression

    if len(metrics) > 1 and not suggest:
        raise InputError(f"{len(metrics)} metrics files given: checking takes one run (several only with --suggest)")
    paths = [metrics_file(p) for p in metrics]
    if suggest and writes_onto(thresholds):
        raise InputError(f"--suggest: standard output is the thresholds file {thresholds}, which the shell "
                         f"emptied before scape could read it; restore it from git and write the "
                         f"suggestion to another file, then move that over it")
    runs = [read_json(p, expect=dict) for p in paths]
    th = regression.load_thresholds(thresholds)
    if suggest:
        typer.echo(regression.suggest(runs[0], th, where=paths[0], others=list(zip(runs[1:], paths[1:]))), nl=False)
        return
    path, m = paths[0], runs[0]
    rows = regression.check(m, th, where=path)
    for r in rows:
        typer.echo(("ok    " if r.ok else "FAIL  ") + r.message)
    bad = [r for r in rows if not r.ok]
    if bad:
        typer.echo(f"{len(bad)} of {len(rows)} figures regressed", err=True)
        raise typer.Exit(code=1)
    typer.echo(f"all {len(rows)} figures within their thresholds")

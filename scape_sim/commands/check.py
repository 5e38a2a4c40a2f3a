"""``scape check``: a run's metrics against the accuracy thresholds stored in the repository."""

from __future__ import annotations

from pathlib import Path

import typer

from scape_sim.commands.base import command

DEFAULT = Path(__file__).resolve().parents[2] / "tests" / "regression" / "quickstart.toml"


@command("check")
def check(
    metrics: Path = typer.Argument(..., help="A run's metrics.json (or the run directory holding it)."),
    thresholds: Path = typer.Option(DEFAULT, "--thresholds", help="Thresholds TOML (STAGE.FIGURE -> min/max)."),
    suggest: bool = typer.Option(False, "--suggest", help="Print a thresholds file re-centred on these metrics."),
) -> None:
    """Check accuracy figures against thresholds; exit 1 naming every figure that moved."""
    from scape_core.io.files import read_json
    from scape_sim import regression

    m = read_json(metrics / "metrics.json" if metrics.is_dir() else metrics)
    th = regression.load_thresholds(thresholds)
    if suggest:
        typer.echo(regression.suggest(m, th), nl=False)
        return
    rows = regression.check(m, th)
    for r in rows:
        typer.echo(("ok    " if r.ok else "FAIL  ") + r.message)
    bad = [r for r in rows if not r.ok]
    if bad:
        typer.echo(f"{len(bad)} of {len(rows)} figures regressed", err=True)
        raise typer.Exit(code=1)
    typer.echo(f"all {len(rows)} figures within their thresholds")

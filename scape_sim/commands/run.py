"""``scape run``: run a scenario end to end (resumable), write metrics.json and report.html."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from scape_core.errors import InputError
from scape_sim.commands.base import command


@command("run", on_interrupt="finished stages are kept; rerun the same command to resume")
def run(
    scenario: Path = typer.Argument(..., help="Scenario TOML file (see scenarios/)."),
    out: Path = typer.Option(..., "--out", help="Run folder: stages/, metrics.json, report.html, run.log."),
    force: bool = typer.Option(False, "--force", help="Rerun every stage even if it is cached."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of the dask cluster (tcp://HOST:PORT) for "
                                  "a sweep with scheduler = \"cluster\" (default: DASK_SCHEDULER_ADDRESS)."),
) -> None:
    """Run a scenario's stages in order; finished stages are reused, an interrupted run resumes."""
    from scape_core.validate import check_output_dir
    from scape_sim.runner import run_scenario
    from scape_sim.progress import SETTINGS
    from scape_sim.scenario import load_scenario

    scn = load_scenario(scenario)  # validated before any work starts
    check_output_dir(out)
    if scheduler is not None:
        import dask

        if "://" not in scheduler:
            raise InputError(f"--scheduler {scheduler!r}: expected a dask address such as tcp://HOST:PORT")
        dask.config.set({"scheduler-address": scheduler})
    if scn.sweep is not None and scn.sweep.scheduler == "cluster":
        from scape_sim.sweep import cluster_address

        cluster_address()  # refused now, not after the stages before the sweep
    t0 = time.time()

    def show(name: str, state: str) -> None:
        if not SETTINGS.quiet:          # the stages' own progress follows each "running" line
            typer.echo(f"[{time.time() - t0:7.1f}s] {name}: {state}", err=True)

    metrics = run_scenario(scn, out, force=force, on_stage=show)
    typer.echo(f"done in {time.time() - t0:.1f} s: {out / 'report.html'} and {out / 'metrics.json'}")
    for name, st in metrics["stages"].items():
        typer.echo(f"  {name:<12} {st['seconds']:8.1f} s")

"""``scape checkset``: write a dev or sealed check set of held-out cases from the varied world."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from scape_sim.commands.base import command
from scape_sim.progress import Progress


@command("checkset")
def checkset(
    out: Path = typer.Option(..., "--out", help="Output folder (cases/, truth.npz, manifest.json)."),
    kind: str = typer.Option("hard", "--kind",
                             help="'hard': hard poses at any heading; 'population': the scanning stance, facing "
                                  "the sensor within 20 degrees (a body-scan survey)."),
    split: str = typer.Option("check", "--split",
                              help="'check': the sealed set (its seed is fixed; report it, never tune on it); "
                                   "'dev': the set to tune on."),
    cases: int = typer.Option(12, "--cases", help="Number of cases (1..1000); more cases keep the first ones."),
    seed: int | None = typer.Option(None, "--seed", help="dev split only: another seed (default 1234)."),
) -> None:
    """Held-out people of a real population's stature and BMI, in hard poses or the scanning stance,
    at any heading, each with a single depth camera placed as a person would set it up."""
    from scape_core.validate import check_output_dir
    from scape_sim.checkset import generate_check_set

    check_output_dir(out)
    t0 = time.time()
    with Progress() as p:
        task = p.task("checkset", cases, "cases")
        manifest = generate_check_set(out, kind=kind, split=split, n=cases, seed=seed,
                                      progress=lambda done, total, what: task.update(done))
    typer.echo(f"wrote the {manifest['split']} set ({manifest['kind']}, seed {manifest['seed']}"
               f"{', sealed' if manifest['sealed'] else ''}): {cases} cases to {out} in {time.time() - t0:.1f} s")

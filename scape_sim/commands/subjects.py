"""``scape subjects``: write the ground-truth pose and body data sets."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from scape_sim.commands.base import check_seed, command
from scape_sim.progress import Progress, dataset_tasks


@command("subjects")
def subjects(
    out: Path = typer.Option(..., "--out", help="Output folder (pose/, body/, truth/, manifest.json)."),
    poses: int = typer.Option(70, "--poses", help="Poses of the pose data set (>= 1; the template pose is first)."),
    bodies: int = typer.Option(37, "--bodies", help="People of the body data set (>= 0)."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, byte-identical files)."),
    tissue: float = typer.Option(1.0, "--tissue", help="Soft-tissue amplitude (0 = plain dual-quaternion skinning)."),
    population: str = typer.Option("survey", "--population",
                                   help="How the body data set's adults are drawn: 'survey' (stature and BMI of a "
                                        "real adult population, docs/subjects.md) or 'uniform' (anny's axes uniform)."),
) -> None:
    """Generate GT people: one person in N poses and M people in a similar stance (anny body model)."""
    from scape_core.validate import check_output_dir
    from scape_sim.subjects import generate_datasets

    check_seed("--seed", seed)
    check_output_dir(out)
    t0 = time.time()
    with Progress() as p:
        manifest = generate_datasets(out, n_poses=poses, n_bodies=bodies, seed=seed, tissue=tissue, population=population,
                                     progress=dataset_tasks(p, "subjects"))
    typer.echo(
        f"wrote {len(manifest['pose']['meshes'])} pose + {len(manifest['body']['meshes'])} body meshes "
        f"({manifest['n_vertices']} vertices each) to {out} in {time.time() - t0:.1f} s"
    )

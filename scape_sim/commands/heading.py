"""``scape learn-heading`` and ``scape learn-markers``: train the learned heading estimate of the marker-free search, and the learned marker estimate that starts the fit, on simulated views."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

from scape_sim.commands.base import command
from scape_sim.progress import Progress


@command("learn-heading")
def learn_heading(
    out: Path = typer.Option(Path("heading_net.npz"), "--out",
                             help="Weights file to write (the shipped one: scape_core/data/heading_net.npz)."),
    views: int = typer.Option(4000, "--views", help="Simulated single views to train on (1..100000)."),
    epochs: int = typer.Option(30, "--epochs", help="Passes over the views (1..1000)."),
    seed: int = typer.Option(7, "--seed", help="Seed of the views and of the training (never the check sets' seed)."),
    views_file: Path | None = typer.Option(None, "--views-file",
                                           help="Reuse (or, when missing, write) the views in this .npz."),
) -> None:
    """Make labelled single Kinect views of simulated people (survey population, hard and ordinary
    poses, any heading, the camera placed as a person would) and train the small network that tells
    the marker-free search which way a person faces. Prints the held-out accuracy."""
    from scape_core.errors import InputError
    from scape_core.completion.heading_net import save_weights
    from scape_sim.heading_training import load_views, save_views, train_network, training_views

    if not 1 <= epochs <= 1000:
        raise InputError(f"--epochs: expected 1..1000, got {epochs}")
    t0 = time.time()
    if views_file is not None and views_file.is_file():
        data = load_views(views_file)
        typer.echo(f"views: {len(data.headings)} from {views_file}")
    else:
        with Progress() as p:
            task = p.task("views", views, "views")
            data = training_views(views, seed, progress=lambda done, total, what: task.update(done))
        if views_file is not None:
            save_views(views_file, data, seed)
        typer.echo(f"views: {len(data.headings)} made in {time.time() - t0:.0f} s")
    t1 = time.time()
    with Progress() as p:
        task = p.task("training", epochs, "epochs")
        net, report = train_network(data, epochs=epochs, seed=seed,
                                    progress=lambda done, total, what: task.update(done))
    cmd = f"scape learn-heading --views {views} --epochs {epochs} --seed {seed}"
    if views_file is not None:
        cmd += f" --views-file {views_file.name}"
    meta = {"command": cmd, "views": len(data.headings),
            "epochs": epochs, "seed": seed, **report}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_weights(out, net, meta)
    typer.echo(f"trained in {time.time() - t1:.0f} s; held out {report.get('validation_views', 0)} views: "
               f"median error {report.get('median_error_deg', float('nan')):.1f} deg, within 22.5 deg "
               f"{100 * report.get('within_22_5', float('nan')):.0f} %, within 45 deg {100 * report.get('within_45', float('nan')):.0f} %, "
               f"front-back flips (over 135 deg) {100 * report.get('flips_over_135', float('nan')):.1f} %")
    typer.echo(f"wrote {out} ({out.stat().st_size // 1024} KiB)")
    typer.echo(json.dumps(meta))


@command("learn-markers")
def learn_markers(
    out: Path = typer.Option(Path("marker_net.npz"), "--out",
                             help="Weights file to write (the shipped one: scape_core/data/marker_net.npz)."),
    views: int = typer.Option(4000, "--views", help="Simulated single views to train on (1..100000)."),
    epochs: int = typer.Option(40, "--epochs", help="Passes over the views (1..1000)."),
    seed: int = typer.Option(11, "--seed", help="Seed of the views and of the training (never the check sets' seed)."),
    views_file: list[Path] = typer.Option([], "--views-file",
                                          help="Train on the views in these .npz files (repeatable; views made by "
                                               "learn-heading before markers were recorded lack them); when none of "
                                               "them exists, views are made (--views, --seed) and written to the first."),
) -> None:
    """Make labelled single Kinect views of simulated people (as learn-heading does, each labelled
    with where the mocap markers lie on the true body) and train the network that estimates them:
    the learned start of marker-free completion (`init.method = "learned"`). Prints the held-out
    marker error."""
    import numpy as np

    from scape_core.completion.marker_net import save_weights
    from scape_core.errors import InputError
    from scape_sim.heading_training import TrainingViews, load_views, save_views, training_views
    from scape_sim.marker_training import train_marker_network

    if not 1 <= epochs <= 1000:
        raise InputError(f"--epochs: expected 1..1000, got {epochs}")
    t0 = time.time()
    existing = [f for f in views_file if f.is_file()]
    sources: list[dict] = []
    if existing:
        if len(existing) != len(views_file):
            missing = [str(f) for f in views_file if not f.is_file()]
            raise InputError(f"--views-file: {', '.join(missing)} not found (give only existing files, or one to write)")
        parts = [load_views(f) for f in existing]
        for f, v in zip(existing, parts):
            sources.append({"file": f.name, "views": len(v.headings), "seed": int(np.load(f)["seed"])})
        data = TrainingViews(np.concatenate([v.images for v in parts]), np.concatenate([v.headings for v in parts]),
                             [n for v in parts for n in v.names],
                             None if any(v.markers is None for v in parts) else np.concatenate([v.markers for v in parts]))
        typer.echo(f"views: {len(data.headings)} from {', '.join(str(f) for f in existing)}")
    else:
        with Progress() as p:
            task = p.task("views", views, "views")
            data = training_views(views, seed, progress=lambda done, total, what: task.update(done))
        if views_file:
            save_views(views_file[0], data, seed)
        sources.append({"file": views_file[0].name if views_file else None, "views": len(data.headings), "seed": seed})
        typer.echo(f"views: {len(data.headings)} made in {time.time() - t0:.0f} s")
    t1 = time.time()
    with Progress() as p:
        task = p.task("training", epochs, "epochs")
        net, names, report = train_marker_network(data, epochs=epochs, seed=seed,
                                                  progress=lambda done, total, what: task.update(done))
    cmd = f"scape learn-markers --epochs {epochs} --seed {seed}"
    cmd += "".join(f" --views-file {f.name}" for f in views_file) if views_file else f" --views {views}"
    meta = {"command": cmd, "views": len(data.headings), "view_sources": sources, "epochs": epochs, "seed": seed,
            "markers": names, **report}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_weights(out, net, meta)
    typer.echo(f"trained in {time.time() - t1:.0f} s; held out {report.get('validation_views', 0)} views: "
               f"marker error mean {report.get('mean_error_mm', float('nan')):.0f} mm, median "
               f"{report.get('median_error_mm', float('nan')):.0f} mm, p90 {report.get('p90_error_mm', float('nan')):.0f} mm "
               f"(hard poses: mean {report.get('hard_pose_mean_mm', float('nan')):.0f} mm)")
    typer.echo(f"wrote {out} ({out.stat().st_size // 1024} KiB)")
    typer.echo(json.dumps({k: v for k, v in meta.items() if k not in ("markers", "marker_rms_mm")}))

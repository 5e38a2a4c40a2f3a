"""``scape learn-pose``, ``scape fit`` and ``scape evaluate-pose``: the SCAPE pose model.

* ``learn-pose MESH_DIR --out pose_model.npz``: skeleton, pose deformations and regression from any
  folder of meshes in correspondence (the first mesh by name, or ``--template``, is the template).
* ``fit --model M MESH --out OUT.ply``: the model's reconstruction of a mesh in the template's
  topology, with its per-vertex error (m) as the PLY vertex property ``error``; prints mean/p95.
* ``evaluate-pose DATA_DIR``: the held-out evaluation against ground truth (a ``scape subjects``
  folder), SCAPE vs rigid parts vs LBS, as JSON.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import typer

from scape_sim.commands.base import command


@command("learn-pose")
def learn_pose(
    mesh_dir: Path = typer.Argument(..., help="Folder of registered meshes sharing one topology (PLY, OBJ, OFF, STL)."),
    out: Path = typer.Option(..., "--out", help="Model file to write (.npz)."),
    template: Path = typer.Option(None, "--template", help="Template mesh (default: the first mesh by name)."),
    parts: int = typer.Option(16, "--parts", help="Number of rigid parts of the skeleton."),
    seed: int = typer.Option(0, "--seed", help="Seed of the skeleton's over-segmentation."),
    smoothness: float = typer.Option(0.1, "--smoothness", help="w_s of the Q estimation in units of h^2 (h = mean edge length)."),
    ridge: float = typer.Option(1e-4, "--ridge", help="Ridge of the twist regression (rad^2 per pose)."),
) -> None:
    """Learn the articulated skeleton and the SCAPE pose deformation model from registered meshes."""
    from scape_core.model.scape_model import PoseLearningSettings, learn_pose_model
    from scape_core.model.registered_meshes import load_registered_meshes
    from scape_core.validate import check_output_file
    from scape_sim.progress import progress_task

    t0 = time.time()
    # refused before any work: a --out that is a folder or lies under a file, a bad setting
    check_output_file(out)
    settings = PoseLearningSettings(n_parts=parts, seed=seed, smoothness=smoothness, ridge=ridge)
    X, F, Ys, names = load_registered_meshes(mesh_dir, template)
    typer.echo(f"read {len(Ys)} meshes ({len(X)} vertices, {len(F)} triangles), template {names[0]}", err=True)
    with progress_task("learn-pose", unit="steps") as bar:
        model = learn_pose_model(X, F, Ys, settings, where=str(mesh_dir), progress=bar)
    model = dataclasses.replace(model, settings={**model.settings, "template": names[0], "meshes": names})
    model.save(out)
    s = model.settings["seconds"]
    sk = model.settings["skeleton"]
    n_warn = len(sk.get("warnings", []))
    sc = np.asarray(model.settings["instance_scale"]["scales"])
    far = int(np.argmax(np.abs(np.log(sc))))
    typer.echo(f"mesh sizes beside the pose: standard deviation {100 * np.std(sc):.2f} %, farthest {names[far]} "
               f"({100 * (sc[far] - 1):+.2f} %; each mesh's scale is in the model's settings, instance_scale)",
               err=True)
    typer.echo(
        f"wrote {out}: {model.n_parts} parts, {model.n_joints} joints, learned from {len(Ys)} meshes in "
        f"{s['total']:.1f} s (skeleton {s['skeleton']:.1f}, Q {s['deformations']:.1f}, regression "
        f"{s['regression']:.1f}); total {time.time() - t0:.1f} s; largest patch rotation "
        f"{sk['largest_patch_rotation_deg']:.1f} deg"
        + (f"; {n_warn} warning{'s' if n_warn > 1 else ''} about the skeleton (logged above)" if n_warn else "")
    )


@command("fit")
def fit(
    mesh: Path = typer.Argument(..., help="Mesh in the model template's topology."),
    model: Path = typer.Option(..., "--model", help="Model file from `scape learn-pose`."),
    out: Path = typer.Option(..., "--out", help="Reconstruction to write (.ply, with per-vertex `error` in m)."),
    rigid: bool = typer.Option(False, "--rigid", help="Rigid parts only (Q = I), the baseline."),
) -> None:
    """Fit the model's pose to a mesh and write its reconstruction and per-vertex error."""
    from scape_core.errors import InputError
    from scape_core.io.mesh import load_mesh, save_ply
    from scape_core.model.scape_model import ScapeModel, fit_pose
    from scape_core.model.registered_meshes import same_topology

    m = ScapeModel.load(model)
    Y, F = load_mesh(mesh)
    if len(Y) != m.n_vertices:
        raise InputError(f"{mesh}: {len(Y)} vertices, the model's template has {m.n_vertices}")
    same_topology(m.template_vertices, m.faces, Y, F, str(mesh), "the model's template")
    t0 = time.perf_counter()
    res = fit_pose(m, Y, pose_deformation=not rigid, where=str(mesh))
    dt = time.perf_counter() - t0
    save_ply(out, res.vertices, m.faces, vertex_attributes={"error": res.errors.astype(np.float32)})
    typer.echo(
        f"wrote {out}: per-vertex error mean {res.errors.mean() * 1e3:.2f} mm, p95 "
        f"{np.percentile(res.errors, 95) * 1e3:.2f} mm, max {res.errors.max() * 1e3:.2f} mm ({dt * 1e3:.0f} ms)"
    )


@command("evaluate-pose")
def evaluate_pose(
    data_dir: Path = typer.Argument(..., help="A `scape subjects` folder (pose/, truth/pose.npz)."),
    heldout: int = typer.Option(10, "--heldout", help="Poses held out of training."),
    seed: int = typer.Option(0, "--seed", help="Seed of the held-out split."),
    parts: int = typer.Option(16, "--parts", help="Number of rigid parts."),
    out: Path = typer.Option(None, "--out", help="Write the JSON report here (default: print a summary only)."),
    model_out: Path = typer.Option(None, "--model-out", help="Also save the learned model."),
) -> None:
    """Held-out evaluation against ground truth: skeleton agreement; SCAPE vs rigid vs LBS errors."""
    from scape_core.io.files import write_json
    from scape_core.model.scape_model import PoseLearningSettings
    from scape_sim.evaluate.pose_model import evaluate_pose_model, format_report
    from scape_sim.progress import progress_task

    with progress_task("evaluate-pose", unit="steps") as bar:
        rep = evaluate_pose_model(data_dir, heldout, seed, PoseLearningSettings(n_parts=parts), progress=bar)
    model = rep.pop("model")
    if model_out is not None:
        model.save(model_out)
    if out is not None:
        write_json(out, rep)
    typer.echo(format_report(rep))

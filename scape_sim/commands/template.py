"""``scape template``: the closed, manifold, hole-filled template mesh from the template-pose scan."""

from __future__ import annotations

from pathlib import Path

import typer

from scape_core.errors import InputError
from scape_sim.commands.base import command


@command("template")
def template(
    scan: Path = typer.Argument(..., help="Scan of the template pose (scape scan PLY, or any PLY/OBJ/OFF point cloud or mesh)."),
    out: Path = typer.Option(..., "--out", help="Output template mesh (.ply)."),
    vertices: int = typer.Option(12500, "--vertices", help="Target number of vertices."),
    depth: int = typer.Option(9, "--depth", help="Poisson octree depth."),
    oracle: Path = typer.Option(None, "--oracle", help="Ablation: use this (GT) mesh as the template instead of the scan."),
    gt: Path = typer.Option(None, "--gt", help="GT mesh of the template pose (input frame of `scape scan`): report the template's surface error."),
) -> None:
    """Build the template mesh (screened Poisson hole filling + decimation) and write T.ply + T.json."""

    from scape_core.io.files import write_json
    from scape_core.io.mesh import load_mesh, save_ply
    from scape_core.io.scan_file import load_scan_file
    from scape_core.registration.template import build_template, template_from_mesh

    from scape_core.validate import check_output_file
    from scape_sim.progress import progress_task

    if out.suffix.lower() != ".ply":
        raise InputError(f"{out}: the template is written as .ply")
    # refused before any work: --out (or its .json sidecar) a folder, or under a file; bad sizes
    check_output_file(out)
    check_output_file(out.with_suffix(".json"), flag="--out (its .json report)")
    if vertices < 100:
        raise InputError(f"--vertices must be >= 100, got {vertices}")
    if not 1 <= depth <= 12:
        raise InputError(f"--depth must be from 1 to 12 (the Poisson octree depth), got {depth}")
    with progress_task("template", unit="steps") as bar:
        if oracle is not None:
            bar.update(0, 1, f"from the mesh {oracle.name}")
            V, F = load_mesh(oracle)
            res = template_from_mesh(V, F, vertices if vertices < len(V) else None, where=str(oracle))
            bar.update(1, 1, "done")
        else:
            P, N = load_scan_file(scan)
            res = build_template(P, N, n_vertices=vertices, depth=depth, where=str(scan), progress=bar)
    diag = dict(res.diagnostics)
    if gt is not None:
        from scape_sim.evaluate.registration import evaluate_template

        gV, gF = load_mesh(gt)
        if oracle is None and scan.with_suffix(".json").exists():
            # a `scape scan` scan lives in the scanner frame: bring the GT there first
            from scape_core.io.scan import Scan
            from scape_sim.markers import apply_transform

            try:
                gV = apply_transform(gV, Scan.load(scan).transform)
            except InputError:
                pass
        diag["surface_error"] = evaluate_template(res.vertices, res.faces, gV, gF)
    save_ply(out, res.vertices, res.faces)
    write_json(out.with_suffix(".json"), diag)
    msg = f"template: {len(res.vertices)} vertices, {len(res.faces)} faces, watertight={diag.get('watertight')}"
    if "surface_error" in diag:
        e = diag["surface_error"]
        msg += f"; surface error template->GT mean {e['template_to_gt_mean_mm']:.2f} mm, GT->template mean {e['gt_to_template_mean_mm']:.2f} mm"
    typer.echo(f"{msg} -> {out}")

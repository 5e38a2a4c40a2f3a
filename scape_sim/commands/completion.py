"""``scape learn-shape``, ``scape complete`` and ``scape marker-map``: body shape and completion.

* ``learn-shape MESH_DIR --model pose_model.npz --out model.npz``: the body-shape PCA from a folder
  of registered body meshes (the model's topology), added to the model file; optionally a marker
  map (``--marker-map``) and pose candidates for marker-free scans (``--pose-dir``: the pose data
  set's meshes) are stored with it.
* ``complete --model M (SCAN | --markers Z.json) --out OUT.ply``: shape completion; writes the
  mesh and a JSON report beside it (pose, shape, diagnostics, iteration log).
* ``marker-map OUT.json``: the simulated mocap layout's name -> template vertex map (anny topology).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import typer

from scape_sim.commands.base import command


@command("learn-shape")
def learn_shape(
    mesh_dir: Path = typer.Argument(..., help="Folder of registered body meshes (one per person) in the model's topology."),
    model: Path = typer.Option(..., "--model", help="Pose model file from `scape learn-pose`."),
    out: Path = typer.Option(..., "--out", help="Model file to write (.npz; the pose model plus the shape model)."),
    components: int = typer.Option(10, "--components", help="PCA components to keep (at most people - 1)."),
    smoothness: float = typer.Option(0.1, "--smoothness", help="w_s of the S estimation in units of h^2."),
    marker_map: Path = typer.Option(None, "--marker-map", help="JSON name -> template vertex id to store with the model."),
    pose_dir: Path = typer.Option(None, "--pose-dir", help="Pose data set meshes: store up to 24 of their poses as "
                                                          "candidates for marker-free scan completion (and learn "
                                                          "the pose prior from them if the pose model has none)."),
) -> None:
    """Learn the SCAPE body-shape model (S per triangle, PCA) and add it to the model file."""
    from scape_core.completion.init import select_pose_candidates
    from scape_core.completion.marker_map import with_marker_map
    from scape_core.errors import InputError
    from scape_core.model.scape_model import ScapeModel
    from scape_core.model.registered_meshes import load_registered_meshes, same_topology
    from scape_core.model.pose_prior import learn_pose_prior
    from scape_core.model.shape_model import ShapeLearningSettings, learn_shape_model
    from scape_core.model.skeleton import part_motions

    from scape_core.completion.marker_map import read_marker_map
    from scape_core.validate import check_output_file
    from scape_sim.progress import progress_task

    check_output_file(out)
    t0 = time.time()
    m = ScapeModel.load(model)
    mm = read_marker_map(marker_map, m.n_vertices) if marker_map is not None else None
    mesh_dir = Path(mesh_dir)
    # the folder's meshes share one topology (checked, naming the file); it must be the model's
    X, F, Ys, names = load_registered_meshes(mesh_dir)
    if X.shape != m.template_vertices.shape:
        raise InputError(f"{mesh_dir / names[0]}: {len(X)} vertices, the model's template has {m.n_vertices}")
    same_topology(m.template_vertices, m.faces, X, F, str(mesh_dir / names[0]), "the model's template")
    typer.echo(f"read {len(Ys)} body meshes", err=True)
    with progress_task("learn-shape", unit="steps") as bar:
        m2, stats = learn_shape_model(m, None, None, Ys, components,
                                      ShapeLearningSettings(n_components=components, smoothness=smoothness),
                                      where=str(mesh_dir), progress=bar)
    if mm is not None:
        m2 = with_marker_map(m2, mm)
    if pose_dir is not None:
        _, _, P, _ = load_registered_meshes(pose_dir)
        if P.shape[1:] != m.template_vertices.shape:
            raise InputError(f"{pose_dir}: meshes are not in the model's topology")
        R, _ = part_motions(m.template_vertices, P, m.faces, m.face_parts, m.n_parts)
        pc = select_pose_candidates(m2, m2.skeleton.joint_twists(R), 24)
        m2 = dataclasses.replace(m2, pose_candidates=pc)
        if m2.pose_prior is None:   # a pose model saved before the prior existed
            m2 = dataclasses.replace(m2, pose_prior=learn_pose_prior(R, m.part_parent))
            typer.echo(f"learned the pose prior from the {len(P)} poses of {pose_dir}", err=True)
    if m2.pose_prior is None:
        typer.echo("note: the pose model has no pose prior (learned before it existed): completion runs without "
                   "one; learn the pose model again, or give --pose-dir", err=True)
    m2.save(out)
    ve = ", ".join(f"{100 * v:.1f}" for v in stats.variance_explained[:6])
    typer.echo(f"wrote {out}: {stats.n_components} shape components from {stats.n_instances} people explain "
               f"{100 * stats.cumulative_explained[-1]:.1f} % of the variance (first: {ve} %); re-synthesis "
               f"error {stats.pca_error_mm.mean():.2f} mm (unprojected S {stats.fit_error_mm.mean():.2f} mm); "
               f"{time.time() - t0:.1f} s")


@command("complete")
def complete_cmd(
    scan: Path = typer.Argument(None, help="Scan (scape-scan PLY, or any point cloud / mesh with or without normals)."),
    model: Path = typer.Option(..., "--model", help="Model file (pose model, ideally with a shape model)."),
    out: Path = typer.Option(..., "--out", help="Completed mesh to write (.ply); a JSON report goes beside it."),
    markers: Path = typer.Option(None, "--markers", help="Marker JSON (name -> [x, y, z] m)."),
    marker_map: Path = typer.Option(None, "--marker-map", help="JSON name -> template vertex id (default: the model's)."),
    mean_shape: bool = typer.Option(False, "--mean-shape", help="Hold the shape at the PCA mean."),
    sensor: str = typer.Option(None, "--sensor", metavar="X,Y,Z",
                               help="Sensor position (m) in the scan's coordinates: turns the scan's normals "
                                    "(given or estimated) to face it, and for a single view checks whether the "
                                    "completed body lies where the camera saw empty space; '0,0,0' for a depth "
                                    "image in camera coordinates. Default: the camera a scape-scan from one depth camera "
                                    "records; else none (a scan without normals is oriented from its shape)."),
    restarts: int = typer.Option(None, "--restarts", min=1, max=64,
                                 help="Marker-free scan: run this many whole fits (seeds 0, 1, ...; in parallel on "
                                      "the CPUs) and keep the one the completion objective scores lowest. "
                                      "Default: the settings' (CompletionSettings.restarts.count)."),
    init: str = typer.Option("articulated", "--init",
                             help="Marker-free start: 'articulated' (the pose search) or 'learned' (virtual markers "
                                  "from the learned estimate place the model; the search runs only when that fit "
                                  "fails; suited to all-around scans, docs/completion.md)."),
) -> None:
    """Complete a full mesh from markers and/or a (partial) scan with the SCAPE model."""
    from scape_core.completion.complete import complete
    from scape_core.errors import InputError
    from scape_core.io.files import write_json
    from scape_core.io.markers import read_markers
    from scape_core.io.mesh import save_ply
    from scape_core.model.scape_model import ScapeModel
    from scape_core.io.scan_file import load_scan_file

    from scape_core.completion.marker_map import read_marker_map
    from scape_core.validate import check_output_file
    from scape_sim.progress import progress_task

    if scan is None and markers is None:
        raise InputError("give a SCAN and/or --markers")
    if init not in ("articulated", "learned"):
        raise InputError(f"--init: expected 'articulated' or 'learned', got {init!r}")
    check_output_file(out)
    m = ScapeModel.load(model)
    Z = read_markers(markers) if markers is not None else None
    mm = read_marker_map(marker_map, m.n_vertices) if marker_map is not None else None
    P = N = None
    if scan is not None:
        if not Path(scan).exists():
            raise InputError(f"{scan}: file not found")
        P, N = load_scan_file(scan)
    sensor_xyz = views = None
    if sensor is not None:
        try:
            sensor_xyz = np.array([float(v) for v in sensor.split(",")])
        except ValueError:
            sensor_xyz = None
        if sensor_xyz is None or sensor_xyz.shape != (3,) or not np.isfinite(sensor_xyz).all():
            raise InputError(f"--sensor: expected three numbers X,Y,Z in metres, got {sensor!r}")
        if scan is None:
            raise InputError("--sensor needs a SCAN")
    elif scan is not None and Path(scan).suffix.lower() == ".ply" and Path(scan).with_suffix(".json").exists():
        from scape_core.io.scan import Scan

        try:                                  # a scape-scan records where its heads were
            loaded = Scan.load(scan)
            sensor_xyz, views = loaded.camera_position(), loaded.head_views()
        except InputError:
            sensor_xyz = None
        if sensor_xyz is not None:
            typer.echo(f"{scan}: one depth camera at {', '.join(f'{v:.3f}' for v in sensor_xyz)} m (from the "
                       "scan's rig): the completed body is checked against the space it saw empty", err=True)
    fixed = np.zeros(len(m.shape_basis)) if (mean_shape and m.has_shape_model) else None
    from scape_core.completion.settings import CompletionSettings

    st = CompletionSettings().merged({"init": {"method": init}, **({} if restarts is None else
                                                                   {"restarts": {"count": restarts}})})
    with progress_task("complete", unit="steps") as bar:
        res = complete(m, Z, P, N, marker_map=mm, fixed_shape=fixed, sensor_position=sensor_xyz, views=views,
                       settings=st, progress=bar)
    save_ply(out, res.vertices, m.faces)
    rep = {"pose": {"part_rotations": res.part_rotations, "joint_twists": res.joint_twists},
           "shape": None if res.shape is None else res.shape, "translation": res.translation,
           "diagnostics": res.diagnostics, "log": list(res.log)}
    write_json(Path(out).with_suffix(".json"), rep)
    d = res.diagnostics
    msg = (f"wrote {out}: {d['iterations']} iterations in {d['seconds']:.2f} s"
           + (f", marker residual {d['marker_residual_mm']['mean']:.1f} mm" if "marker_residual_mm" in d else "")
           + (f", scan coverage {100 * d['coverage']:.0f} %" if "coverage" in d else "")
           + (f", scan normals {d['scan_normals']}" if "scan_normals" in d else "")
           + (f", the best of {len(d['restarts'])} fits (seed {next(r['seed'] for r in d['restarts'] if r['chosen'])})"
              if d.get("restarts") else "")
           + ((", learned start kept" if d["learned_start"]["kept"] else ", learned start failed: searched")
              if d.get("learned_start") else ""))
    typer.echo(msg)
    for w in res.warnings:
        typer.echo(f"warning: {w}", err=True)
    if res.low_confidence:
        typer.echo("warning: LOW CONFIDENCE: the data do not pin the body down; see the report", err=True)


@command("marker-map")
def marker_map_cmd(out: Path = typer.Argument(..., help="JSON file to write (name -> template vertex id).")) -> None:
    """Write the simulated mocap layout (52 markers) as a marker map on the anny template topology."""
    from scape_core.io.files import write_json
    from scape_core.validate import check_output_file
    from scape_sim.mocap import MARKER_NAMES, marker_vertices

    check_output_file(out, flag="OUT")
    ids = marker_vertices()
    write_json(out, {n: int(i) for n, i in zip(MARKER_NAMES, ids)})
    typer.echo(f"wrote {out}: {len(ids)} markers")

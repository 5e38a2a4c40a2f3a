"""``scape animate --model M MARKERS --out DIR``: a SCAPE mesh sequence from mocap markers.

Writes ``DIR/animation.npz`` (vertices (F, n, 3) float32 m, faces, fps, shape) and
``DIR/animation.json`` (per-frame diagnostics, timings); with ``--ply-frames`` also
``DIR/frames/frame_####.ply``; with ``--truth TRUTH.npz`` (from ``scape mocap``) also the
evaluation against the GT beside the LBS baseline (``metrics.json``, ``errors.png``) and
``animation.gif``: SCAPE (error-coloured) beside the GT, every ``--gif-step``-th frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from scape_sim.commands.base import command


def render_gif(V: np.ndarray, G: np.ndarray | None, F: np.ndarray, path: Path, fps: float, step: int = 2,
               size: tuple[int, int] = (160, 240), spp: int = 8, vmax_mm: float = 30.0) -> int:
    """Animated GIF of the result (coloured by error when the GT ``G`` is given) beside the GT;
    the camera box has one size for the clip and follows the body's centre (V, G (F, n, 3) m).
    Returns the number of GIF frames."""
    import imageio.v2 as imageio

    from scape_sim.render import SKIN, error_colors, montage, render_mesh

    ref = V if G is None else G
    # one box size for the whole clip (the largest per-frame extent), following the body's centre
    ext = (ref.max(axis=1) - ref.min(axis=1)).max(axis=0) * 0.55 + 0.02
    ext[:2] = ext[:2].max()
    frames = []
    for f in range(0, len(V), max(1, step)):
        c = 0.5 * (ref[f].max(axis=0) + ref[f].min(axis=0))
        lo, hi = c - ext, c + ext
        if G is None:
            img = render_mesh(V[f], F, view="front", size=size, spp=spp, bounds=(lo, hi))
        else:
            err = np.linalg.norm(V[f] - G[f], axis=1) * 1e3
            a = render_mesh(V[f], F, colors=error_colors(err, vmax_mm), view="front", size=size, spp=spp,
                            bounds=(lo, hi))
            b = render_mesh(G[f], F, colors=np.tile(SKIN, (len(G[f]), 1)), view="front", size=size, spp=spp,
                            bounds=(lo, hi))
            img = montage([a, b], cols=2)
        frames.append(img)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=max(1, step) / fps, loop=0)
    return len(frames)


@command("animate")
def animate_cmd(
    markers: Path = typer.Argument(..., help="Marker sequence: .c3d, .trc, .npz or .csv (`scape mocap` writes "
                                             "markers.npz/.csv/.c3d); gaps = missing markers."),
    model: Path = typer.Option(..., "--model", help="Model file with a shape model and a marker map."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    marker_map: Path = typer.Option(None, "--marker-map", help="JSON name -> template vertex id (default: the model's)."),
    ply_frames: bool = typer.Option(False, "--ply-frames", help="Also write one PLY per frame."),
    truth: Path = typer.Option(None, "--truth", help="truth.npz from `scape mocap`: evaluate, plot and render a GIF."),
    shape_frames: int = typer.Option(3, "--shape-frames", help="Frames completed with free shape to estimate beta."),
    fill: bool = typer.Option(False, "--fill", help="In-fill dropped markers by rigid-body gap filling "
                                                    "(default: leave them out; see docs/animation.md)."),
    gif_step: int = typer.Option(2, "--gif-step", help="Every n-th frame in the GIF."),
    no_gif: bool = typer.Option(False, "--no-gif", help="Skip the GIF (with --truth)."),
) -> None:
    """Animate a SCAPE model from a motion-capture marker sequence (one shape, per-frame completion)."""
    from scape_core.animation.animate import AnimationSettings, animate
    from scape_core.completion.marker_map import marker_map_from_model, read_marker_map
    from scape_core.errors import InputError
    from scape_core.io.files import write_json
    from scape_core.model.scape_model import ScapeModel
    from scape_core.validate import check_count, check_output_dir
    from scape_sim.mocap import CaptureTruth, load_mocap

    check_output_dir(out)
    check_count("--gif-step", gif_step, 1, 10**6)
    check_count("--shape-frames", shape_frames, 0, 1000)
    if not Path(model).exists():
        raise InputError(f"{model}: no such model file")
    if not Path(markers).exists():
        raise InputError(f"{markers}: no such marker file")
    m = ScapeModel.load(model)
    mm = (read_marker_map(marker_map, m.n_vertices) if marker_map is not None
          else marker_map_from_model(m))
    Z, names, fps = load_mocap(markers)
    settings = AnimationSettings(shape_frames=shape_frames, fill_missing=fill)

    from scape_sim.progress import progress_task

    with progress_task("animate", unit="frames") as bar:
        anim = animate(m, Z, list(names), fps, settings, marker_map=mm or None, progress=bar)
    anim.save(out / "animation.npz")
    d = anim.diagnostics
    report = {"frames": anim.n_frames, "fps": anim.fps, "seconds": anim.seconds,
              "frames_per_second": anim.frames_per_second, "tracking_fps": d["tracking_fps"],
              "shape": None if anim.shape is None else anim.shape.tolist(),
              "shape_frames": [int(x) for x in d["shape_frames"]], "warnings": d["warnings"],
              "per_frame": {k: np.asarray(d[k]).tolist() for k in
                            ("marker_residual_mm", "observed", "filled", "iterations", "frame_seconds")}}
    if ply_frames:
        import trimesh

        (out / "frames").mkdir(exist_ok=True)
        for f in range(anim.n_frames):
            trimesh.Trimesh(anim.vertices[f], anim.faces, process=False).export(out / "frames" / f"frame_{f:04d}.ply")
    typer.echo(f"animated {anim.n_frames} frames in {anim.seconds:.1f} s ({anim.frames_per_second:.2f} frames/s) "
               f"-> {out / 'animation.npz'}")
    if truth is not None:
        from scape_sim.evaluate.animation import evaluate_animation, lbs_baseline, plot_errors, summary

        tr = CaptureTruth.load(truth)
        if tr.vertices.shape != anim.vertices.shape:
            raise InputError(f"{truth}: GT {tr.vertices.shape} does not match the animation {anim.vertices.shape}")
        lbs = lbs_baseline(m, Z, list(names), mm)
        met = evaluate_animation(anim.vertices, tr, lbs, markers=Z)
        report["evaluation"] = summary(met)
        write_json(out / "metrics.json", summary(met))
        plot_errors(met, out / "errors.png", fps=fps, title=f"{tr.motion}: per-frame vertex error")
        s, b = met["scape"], met["lbs"]
        typer.echo(f"error: SCAPE mean {s['mean_mm']:.1f} p95 {s['p95_mm']:.1f} mm | LBS mean {b['mean_mm']:.1f} "
                   f"p95 {b['p95_mm']:.1f} mm; max jump / GT jump at dropouts {s['dropout_max_jump_ratio']:.2f}")
        if not no_gif:
            n = render_gif(anim.vertices, tr.vertices, anim.faces, out / "animation.gif", fps, step=gif_step)
            typer.echo(f"gif: {n} frames -> {out / 'animation.gif'}")
    write_json(out / "animation.json", report)

"""``scape scan``: scan meshes with a virtual scanner rig.

For every input mesh ``NAME`` it writes, in ``--out``:

* ``NAME.ply``       the scan (points, normals, head id, confidence, grid row/col, range),
* ``NAME.json``      its sidecar (rig, settings, backend that ran, the 4x4 placement transform:
  input frame -> scan frame, ``--up``, ``--heading`` and the placement),
* ``NAME.truth.npz`` the ground truth of every sample (evaluation only).
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from scape_core.errors import InputError
from scape_core.io.mesh import MESH_SUFFIXES
from scape_sim.commands.base import check_seed, command


def collect_inputs(inputs: list[Path]) -> list[Path]:
    """Mesh files named directly, plus the mesh files (sorted) of each folder named."""
    out: list[Path] = []
    for p in inputs:
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in MESH_SUFFIXES)
            if not found:
                raise InputError(f"{p}: folder holds no mesh files ({', '.join(MESH_SUFFIXES)})")
            out.extend(found)
        elif not p.exists():
            raise InputError(f"{p}: file not found")
        else:
            out.append(p)
    stems = [p.stem for p in out]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise InputError(f"several inputs share the name(s) {', '.join(dup)}: outputs would collide")
    return out


@command("scan")
def scan(
    inputs: list[Path] = typer.Argument(..., help="Mesh files (PLY, OBJ, OFF, STL) or folders of meshes."),
    rig: str = typer.Option("cyberware_wbx", "--rig", help="Rig name (cyberware_wbx, kinect_v1_front, wbx_single_head, "
                                                     "front_back: shipped in scape_sim/rigs/) or a .toml file."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    backend: str = typer.Option(None, "--backend", help="mitsuba | open3d | embreex (default: fastest available)."),
    variant: str = typer.Option("auto", "--variant", help="Mitsuba variant: auto | llvm_ad_rgb | cuda_ad_rgb | "
                                "scalar_rgb (default: $SCAPE_MITSUBA_VARIANT, else cuda_ad_rgb on a GPU, else llvm_ad_rgb)."),
    per_hit: str = typer.Option("auto", "--per-hit", help="Where the per-hit work runs: auto | drjit | numpy "
                                "(auto: Dr.Jit kernels with Mitsuba on a JIT variant, else numpy; docs/scanner.md)."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the noise (same seed, same scan)."),
    up: str = typer.Option("z", "--up", help="Up axis of the input: x, y or z (see docs/scanner.md)."),
    heading: float = typer.Option(0.0, "--heading", help="Turn the mesh by DEG about the vertical axis (after --up, "
                                  "before placement; 90: a person facing -y faces +x); kept in the scan's transform."),
    place: bool = typer.Option(True, "--place/--no-place", help="Put the lowest point on the floor and centre x, y."),
    heads: str = typer.Option(None, "--heads", help="Comma-separated head names to keep on (others off)."),
    fov: float = typer.Option(1.0, "--fov", help="Field of view fraction (0, 1] of every head."),
    noise_free: bool = typer.Option(False, "--noise-free", help="Switch dropout, noise, quantization, mixed pixels, outliers off."),
    coverage: bool = typer.Option(True, "--coverage/--no-coverage", help="Compute the GT surface coverage (truth)."),
) -> None:
    """Scan meshes with a virtual range scanner (Cyberware WBX, Kinect v1, ...)."""
    from scape_core.io.mesh import load_mesh
    from scape_sim.progress import progress_task
    from scape_sim.scanner import load_rig, place_mesh, scan_mesh, truth_path
    from scape_sim.scanner.scanner import check_per_hit
    from scape_sim.scanner.variants import requested_variant

    from scape_core.validate import check_output_dir, check_real

    if up not in ("x", "y", "z"):
        raise InputError(f"--up {up!r}: allowed x, y, z")
    check_real("--fov", fov, 0.0, 1.0, low_open=True)
    check_real("--heading", heading, -360.0, 360.0)
    check_seed("--seed", seed)
    check_output_dir(out)
    requested_variant(variant)  # an unknown name fails before any work
    check_per_hit(per_hit)
    r = load_rig(rig)
    if heads:
        r = r.with_heads([h.strip() for h in heads.split(",") if h.strip()])
    if fov != 1.0:
        r = r.with_fov(fov)
    if noise_free:
        r = r.noise_free()
    files = collect_inputs(inputs)
    # read and validate every input before the first scan, so bad input fails fast
    meshes = [(f, *load_mesh(f)) for f in files]
    t0 = time.time()
    lines = []
    with progress_task(f"scan ({r.name})", len(meshes), "scans") as bar:
        for i, (f, V, F) in enumerate(meshes):
            bar.update(i, what=f.name)
            Vw, T = place_mesh(V, up=up, place=place, heading_deg=heading)
            height = float(Vw[:, 2].max() - Vw[:, 2].min())
            if height > 5.0 or height < 0.05:
                typer.echo(f"warning: {f.name} is {height:.3g} m tall after placement; the scanner works in "
                           "metres (is the mesh in millimetres, or is --up wrong?)", err=True)
            s, truth = scan_mesh(Vw, F, r, seed=seed, backend=backend, transform=T, compute_coverage=coverage,
                                 variant=variant, per_hit=per_hit)
            ply = out / f"{f.stem}.ply"
            s.save(ply)
            truth.save(truth_path(ply))
            cov = f", coverage {truth.coverage:.3f}" if coverage else ""
            lines.append(f"{f.name}: {s.n_points} points{cov}, backend {s.settings['backend']}"
                         f"{' (' + s.settings['backend_variant'] + ')' if s.settings.get('backend_variant') else ''}, "
                         f"{s.settings['timings_s']['total_scan']:.2f} s")
            bar.advance()
    for line in lines:
        typer.echo(line)
    typer.echo(f"wrote {len(meshes)} scan(s) to {out} in {time.time() - t0:.1f} s")

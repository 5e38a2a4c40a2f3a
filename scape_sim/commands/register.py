"""``scape register``: non-rigid registration of the template to every scan.

For each scan ``NAME`` it writes, in ``--out``: ``NAME.ply`` (the template deformed onto the
scan: the template's topology), ``NAME.json`` (diagnostics: residuals, coverage, timings, the
Correlated Correspondence summary) and ``NAME.cc.json`` (the CC markers, name -> [x, y, z]).
A registration that does not converge writes ``NAME.unconverged.ply`` instead of ``NAME.ply``,
records its residual in ``NAME.json`` and makes the command exit with code 1.
Scan markers: ``--scan-markers DIR`` holds ``NAME.json`` marker files (name -> [x, y, z]).
Settings: ``--config FILE.toml`` with ``[registration.GROUP]`` tables, one per group of
:class:`scape_core.registration.RegistrationConfig` (``levels``, ``data``, ``scan``, ``start``,
``arap``, ``checks``, ``passes``), and ``[cc.GROUP]`` tables, one per group of
:class:`scape_core.registration.CCConfig` (``sampling``, ``unary``, ``pairwise``, ``inference``),
each holding that group's fields, e.g.::

    [registration.arap]
    rest_shape = "level"
    [registration.passes]
    refine_passes = 2
    [cc.sampling]
    n_candidates = 8

Unknown keys, wrong types and invalid values are a one-line error naming the file and the
dotted key. The settings used (nested the same way) go into every ``NAME.json``. The template is
prepared once (:class:`scape_core.registration.PreparedTemplate`) for all the scans.
Resumable: ``NAME.json`` is written last, and records digests of the template, its markers, the
scan and its markers; a scan whose ``NAME.json`` and mesh are there with the same inputs and
settings is skipped (``--force`` registers it again), so an interrupted run over many scans goes
on where it stopped.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import typer

from scape_core.errors import InputError
from scape_sim.commands.base import command


def _digest(path: Path) -> str:
    """BLAKE2b digest (hex, 16 bytes) of a file's bytes."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _finished(out: Path, stem: str, inputs: dict, settings: dict) -> Path | None:
    """The mesh of an earlier registration of ``stem`` in ``out`` with the same inputs and
    settings (its ``stem.json`` says so and the mesh is there), else None."""
    js = out / f"{stem}.json"
    if not js.exists():
        return None
    try:
        diag = json.loads(js.read_text())
    except (OSError, ValueError):
        return None
    if diag.get("inputs") != inputs or diag.get("settings") != settings:
        return None
    mesh = out / (f"{stem}.ply" if diag.get("converged") else f"{stem}.unconverged.ply")
    return mesh if mesh.exists() else None


def load_register_settings(path: Path | None):
    """``(RegistrationConfig, CCConfig)`` from a TOML file with optional ``[registration]`` and
    ``[cc]`` tables, whose sub-tables mirror the configs' groups (``[registration.levels]``,
    ``[cc.sampling]``, ...); defaults without a file. Raises ConfigError naming the file and the
    dotted key."""
    from dataclasses import field, make_dataclass

    from scape_core.registration.config import CCConfig, RegistrationConfig
    from scape_sim.config import load_toml

    if path is None:
        return RegistrationConfig(), CCConfig()
    settings = make_dataclass("RegisterSettings", [
        ("registration", RegistrationConfig, field(default_factory=RegistrationConfig)),
        ("cc", CCConfig, field(default_factory=CCConfig))], frozen=True)
    s = load_toml(path, settings)
    return s.registration, s.cc


@command("register", on_interrupt="finished registrations are kept; rerun the same command to go on "
                             "where it stopped")
def register_cmd(
    scans: list[Path] = typer.Argument(..., help="Scan files (scape scan PLY, or PLY/OBJ/OFF point clouds or meshes) or folders."),
    template: Path = typer.Option(..., "--template", help="Template mesh (closed, manifold)."),
    template_markers: Path = typer.Option(..., "--template-markers", help="Marker JSON on the template."),
    scan_markers: Path = typer.Option(None, "--scan-markers", help="Folder of NAME.json marker files (default: beside each scan, NAME.markers.json)."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    cc: bool = typer.Option(True, "--cc/--no-cc", help="Add Correlated Correspondence markers."),
    config: Path = typer.Option(None, "--config", help="TOML settings: \\[registration.GROUP] and \\[cc.GROUP] tables (see docs/registration.md)."),
    force: bool = typer.Option(False, "--force", help="Register every scan again, even one already done with the same inputs."),
) -> None:
    """Register the template to every scan (hand markers -> CC markers -> coarse-to-fine non-rigid ICP)."""
    from scape_core.io.files import write_json
    from scape_core.io.markers import read_markers, write_markers
    from scape_core.io.mesh import MESH_SUFFIXES, load_mesh, save_ply
    from scape_core.registration.template import check_usable_template
    from scape_core.io.scan_file import load_scan_file
    from scape_core.registration.pipeline import register_scan
    from scape_core.registration.prepared import PreparedTemplate

    from scape_sim.config import to_dict
    from scape_sim.progress import Progress

    from scape_core.validate import check_output_dir

    check_output_dir(out)
    reg_cfg, cc_cfg = load_register_settings(config)
    TV, TF = load_mesh(template)
    check_usable_template(TV, TF, where=str(template))
    prepared = PreparedTemplate(TV, TF)             # the per-template work, shared by every scan
    tmk = read_markers(template_markers)
    files: list[Path] = []
    for p in scans:
        if p.is_dir():
            files += sorted(q for q in p.iterdir() if q.suffix.lower() in MESH_SUFFIXES and not q.name.endswith(".truth.ply"))
        elif not p.exists():
            raise InputError(f"{p}: file not found")
        else:
            files.append(p)
    if not files:
        raise InputError("no scans given")
    failed = []
    settings = json.loads(json.dumps({"registration": to_dict(reg_cfg), "cc": to_dict(cc_cfg) if cc else None}))
    t_digest = {"template": _digest(template), "template_markers": _digest(template_markers)}
    with Progress() as display:
        scans = display.task("register", total=len(files), unit="scans")
        for i, f in enumerate(files):
            scans.update(i, what=f.name)
            mk_path = (scan_markers / f"{f.stem}.json") if scan_markers else f.with_name(f"{f.stem}.markers.json")
            smk = read_markers(mk_path)
            inputs = {**t_digest, "scan": _digest(f), "scan_markers": _digest(mk_path)}
            done = None if force else _finished(out, f.stem, inputs, settings)
            if done is not None:
                display.echo(f"{f.name}: already registered with these inputs and settings -> {done} (--force to redo)")
                if done.name.endswith(".unconverged.ply"):
                    failed.append(f.name)
                scans.update(i + 1)
                continue
            P, N = load_scan_file(f)
            with display.task(f"  {f.stem}", unit="steps", transient=True) as steps:
                res, ccr = register_scan(TV, TF, P, N, tmk, smk, use_cc=cc, config=reg_cfg, cc_config=cc_cfg,
                                         template=prepared, progress=steps)
            diag = res.diagnostics
            diag["scan"] = str(f)
            diag["inputs"] = inputs
            diag["settings"] = settings
            cc_file = out / f"{f.stem}.cc.json"
            cc_file.unlink(missing_ok=True)                # a stale file of an earlier run
            if ccr is not None:
                diag["correlated_correspondence"] = ccr.diagnostics
                if len(ccr.markers.names):
                    write_markers(cc_file, {n: t for n, t in zip(ccr.markers.names, ccr.markers.targets)},
                                  comment="Correlated Correspondence markers: cc_<template vertex> -> scan position")
                else:
                    display.echo(f"warning: {f}: Correlated Correspondence accepted no markers: the scan matches "
                                 "no part of the template (is it in metres, and the same kind of body?); registered "
                                 "with the hand markers alone", err=True)
            target = out / (f"{f.stem}.ply" if res.converged else f"{f.stem}.unconverged.ply")
            other = out / (f"{f.stem}.unconverged.ply" if res.converged else f"{f.stem}.ply")
            save_ply(target, res.vertices, TF)
            other.unlink(missing_ok=True)                  # a stale mesh of an earlier run
            write_json(out / f"{f.stem}.json", diag)       # last: it marks the scan done
            display.echo(f"{f.name}: {res.message} in {res.times['total']:.1f} s -> {target}")
            if not res.converged:
                failed.append(f.name)
            scans.update(i + 1)
    if failed:
        typer.echo(f"error: {len(failed)} registration(s) did not converge: {', '.join(failed)}", err=True)
        raise typer.Exit(code=1)

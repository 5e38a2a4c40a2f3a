"""``scape register``: non-rigid registration of the template to every scan.

For each scan ``NAME`` it writes, in ``--out``: ``NAME.ply`` (the template deformed onto the
scan: the template's topology), ``NAME.json`` (diagnostics: residuals, coverage, timings, the
Correlated Correspondence summary) and ``NAME.cc.json`` (the CC markers, name -> [x, y, z]).
A registration that does not converge writes ``NAME.unconverged.ply`` instead of ``NAME.ply``,
records its residual in ``NAME.json`` and makes the command exit with code 1.
Scan markers: ``--scan-markers DIR`` holds ``NAME.json`` marker files (name -> [x, y, z]).
Settings: ``--config FILE.toml`` with a ``[registration]`` table (fields of
:class:`scape_core.registration.RegistrationConfig`) and a ``[cc]`` table (fields of
:class:`scape_core.correspondence.CCConfig`); unknown keys, wrong types and invalid values are a
one-line error naming the file and key. The settings used go into every ``NAME.json``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from scape_core.io import InputError
from scape_sim.cli import command


def load_register_settings(path: Path | None):
    """``(RegistrationConfig, CCConfig)`` from a TOML file with optional ``[registration]`` and
    ``[cc]`` tables (defaults without a file). Raises ConfigError naming the file and the key."""
    from dataclasses import field, make_dataclass

    from scape_core.correspondence import CCConfig
    from scape_core.registration import RegistrationConfig
    from scape_sim.config import load_toml

    if path is None:
        return RegistrationConfig(), CCConfig()
    settings = make_dataclass("RegisterSettings", [
        ("registration", RegistrationConfig, field(default_factory=RegistrationConfig)),
        ("cc", CCConfig, field(default_factory=CCConfig))], frozen=True)
    s = load_toml(path, settings)
    return s.registration, s.cc


@command("register")
def register_cmd(
    scans: list[Path] = typer.Argument(..., help="Scan files (scape scan PLY, or PLY/OBJ/OFF point clouds or meshes) or folders."),
    template: Path = typer.Option(..., "--template", help="Template mesh (closed, manifold)."),
    template_markers: Path = typer.Option(..., "--template-markers", help="Marker JSON on the template."),
    scan_markers: Path = typer.Option(None, "--scan-markers", help="Folder of NAME.json marker files (default: beside each scan, NAME.markers.json)."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    cc: bool = typer.Option(True, "--cc/--no-cc", help="Add Correlated Correspondence markers."),
    config: Path = typer.Option(None, "--config", help="TOML settings: [registration] and [cc] tables (see docs/registration.md)."),
) -> None:
    """Register the template to every scan (hand markers -> CC markers -> coarse-to-fine non-rigid ICP)."""
    from scape_core.io import write_json
    from scape_core.markers_io import read_markers, write_markers
    from scape_core.mesh_io import MESH_SUFFIXES, load_mesh, save_ply
    from scape_core.registration import check_template, load_scan_file, register_scan

    from scape_sim.config import to_dict

    reg_cfg, cc_cfg = load_register_settings(config)
    TV, TF = load_mesh(template)
    check_template(TV, TF, where=str(template))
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
    for f in files:
        mk_path = (scan_markers / f"{f.stem}.json") if scan_markers else f.with_name(f"{f.stem}.markers.json")
        smk = read_markers(mk_path)
        P, N = load_scan_file(f)
        res, ccr = register_scan(TV, TF, P, N, tmk, smk, use_cc=cc, config=reg_cfg, cc_config=cc_cfg)
        diag = res.diagnostics()
        diag["scan"] = str(f)
        diag["settings"] = {"registration": to_dict(reg_cfg), "cc": to_dict(cc_cfg) if cc else None}
        if ccr is not None:
            diag["correlated_correspondence"] = ccr.diagnostics
            write_markers(out / f"{f.stem}.cc.json",
                          {n: t for n, t in zip(ccr.markers.names, ccr.markers.targets)},
                          comment="Correlated Correspondence markers: cc_<template vertex> -> scan position")
        target = out / (f"{f.stem}.ply" if res.converged else f"{f.stem}.unconverged.ply")
        save_ply(target, res.vertices, TF)
        write_json(out / f"{f.stem}.json", diag)
        typer.echo(f"{f.name}: {res.message} in {res.times['total']:.1f} s -> {target}")
        if not res.converged:
            failed.append(f.name)
    if failed:
        typer.echo(f"error: {len(failed)} registration(s) did not converge: {', '.join(failed)}", err=True)
        raise typer.Exit(code=1)

"""``scape mocap``: a GT motion sequence and its simulated optical motion capture."""

from __future__ import annotations

from pathlib import Path

import typer

from scape_sim.commands.base import check_seed, command


@command("mocap")
def mocap(
    motion: str = typer.Option("walk", "--motion", help="walk, arm_swings, squat or turn."),
    out: Path = typer.Option(..., "--out", help="Output folder: markers.npz, markers.csv, markers.c3d, truth.npz."),
    fps: float = typer.Option(30.0, "--fps", help="Frames per second (>= 1)."),
    seed: int = typer.Option(0, "--seed", help="Seed for the person and the capture noise."),
    tissue: float = typer.Option(1.0, "--tissue", help="Soft-tissue amplitude."),
    noise: float = typer.Option(0.002, "--noise", help="Marker measurement noise sigma (m)."),
    slide: float = typer.Option(0.004, "--slide", help="Skin-sliding sigma (m)."),
    dropout_rate: float = typer.Option(0.05, "--dropout-rate", help="Dropouts per marker-second."),
) -> None:
    """Animate a new person through a motion and capture it with simulated mocap (52 markers)."""
    from scape_core.validate import check_output_dir
    from scape_sim.mocap import MocapSettings, capture_motion
    from scape_sim.progress import progress_task

    check_seed("--seed", seed)
    check_output_dir(out)
    with progress_task(f"mocap ({motion})", unit="frames") as bar:
        summary = capture_motion(motion, out, seed=seed, fps=fps, tissue=tissue,
                                 settings=MocapSettings(noise_sigma=noise, slide_sigma=slide,
                                                        dropout_rate=dropout_rate), progress=bar)
    typer.echo(f"{summary['motion']}: {summary['frames']} frames at {summary['fps']:g} fps, "
               f"{summary['markers']} markers, {100 * summary['missing_fraction']:.1f}% missing, "
               f"marker error {summary['marker_error_rms_mm']:.1f} mm rms -> {out}")

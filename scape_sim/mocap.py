"""Simulated optical motion capture: a standard skin-marker layout, noise, skin sliding, dropouts.

Layout (:data:`MARKER_LAYOUT`, 52 markers): a full-body set in the spirit of Vicon's Plug-in
Gait plus tracking clusters, named as mocap users know them:

- head (4): LFHD RFHD LBHD RBHD; torso (6): C7 T10 CLAV STRN RBAK NAVL;
- pelvis (4): LASI RASI LPSI RPSI;
- each arm (L*/R*, 9): SHO (acromion), UPA and UPB (upper-arm cluster), ELB (lateral
  epicondyle), ELM (medial), FRM (forearm), WRA and WRB (wrist, thumb and little-finger
  sides), FIN (hand);
- each leg (L*/R*, 10): THI and THB (thigh cluster), KNE (lateral knee), KNM (medial),
  TIB and TIC (shank cluster), ANK (lateral malleolus), HEE, TOE, MT5.

Each marker sits on one vertex of the body model (found on the rest shape from a joint
centre and a direction, as the landmarks are) and is carried to every frame by the
instance's vertices. The simulated capture (:func:`simulate_mocap`) then adds, per marker:

- skin sliding: a smooth random offset in the surface's tangent plane (low-pass filtered
  Gaussian noise, standard deviation ``slide_sigma``, correlation time ``slide_tau``),
- measurement noise: white Gaussian, ``noise_sigma`` per axis,
- dropouts: a marker goes missing (NaN) at a rate of ``dropout_rate`` per marker-second for
  a duration drawn uniformly from ``dropout_frames``.

File formats (:func:`save_mocap` / :func:`load_mocap`, which are
:func:`scape_core.io.mocap.write_mocap` / :func:`~scape_core.io.mocap.read_mocap`): markers
(F, M, 3) metres with NaN where a marker is missing, their names and fps, as NPZ, CSV, C3D (float,
mm, a gap with residual -1) or TRC (mm, empty cells for gaps); the suffix picks the format.
:func:`capture_motion` writes NPZ, CSV and C3D.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import load_npz, save_npz
from scape_core.io.mocap import read_mocap as load_mocap  # noqa: F401  (re-exported: the mocap file reader)
from scape_core.io.mocap import write_mocap as save_mocap

# name -> (bone, direction, allowed parts, fraction along the bone's segment)


def _sided(side: str) -> dict[str, tuple]:
    S, s, x = side.upper(), side, (1.0 if side == "l" else -1.0)
    p = S  # marker prefix
    return {
        f"{p}SHO": (f"upperarm01.{S}", (0.3 * x, 0, 1), (f"upperarm_{s}", "chest"), 0.0),
        f"{p}UPA": (f"upperarm01.{S}", (x, 0, 0), (f"upperarm_{s}",), 0.45),
        f"{p}UPB": (f"upperarm01.{S}", (0.3 * x, 1, 0), (f"upperarm_{s}",), 0.7),
        f"{p}ELB": (f"lowerarm01.{S}", (x, 0.5, 0), (f"upperarm_{s}", f"forearm_{s}"), 0.0),
        f"{p}ELM": (f"lowerarm01.{S}", (-x, 0, 0), (f"upperarm_{s}", f"forearm_{s}"), 0.0),
        f"{p}FRM": (f"lowerarm01.{S}", (x, 0, 0), (f"forearm_{s}",), 0.5),
        f"{p}WRA": (f"wrist.{S}", (0, -1, 0), (f"forearm_{s}", f"hand_{s}"), 0.0),
        f"{p}WRB": (f"wrist.{S}", (0, 1, 0), (f"forearm_{s}", f"hand_{s}"), 0.0),
        f"{p}FIN": (f"wrist.{S}", (x, 0, -0.6), (f"hand_{s}",), 0.0),
        f"{p}THI": (f"upperleg01.{S}", (x, 0, 0), (f"thigh_{s}",), 0.5),
        f"{p}THB": (f"upperleg01.{S}", (0.2 * x, -1, 0), (f"thigh_{s}",), 0.35),
        f"{p}KNE": (f"lowerleg01.{S}", (x, 0, 0), (f"thigh_{s}", f"shin_{s}"), 0.0),
        f"{p}KNM": (f"lowerleg01.{S}", (-x, 0, 0), (f"thigh_{s}", f"shin_{s}"), 0.0),
        f"{p}TIB": (f"lowerleg01.{S}", (x, 0, 0), (f"shin_{s}",), 0.5),
        f"{p}TIC": (f"lowerleg01.{S}", (0.2 * x, -1, 0), (f"shin_{s}",), 0.3),
        f"{p}ANK": (f"foot.{S}", (x, 0, 0), (f"shin_{s}", f"foot_{s}"), 0.0),
        f"{p}HEE": (f"foot.{S}", (0, 1, -0.6), (f"foot_{s}",), 0.0),
        f"{p}TOE": (f"toe2-1.{S}", (0, -1, 0.4), (f"foot_{s}",), 0.0),
        f"{p}MT5": (f"toe5-1.{S}", (x, 0, 0.3), (f"foot_{s}",), 0.0),
    }


MARKER_LAYOUT: dict[str, tuple] = {
    "LFHD": ("head", (0.5, -1, 0.6), ("head",), 0.0),
    "RFHD": ("head", (-0.5, -1, 0.6), ("head",), 0.0),
    "LBHD": ("head", (0.5, 1, 0.6), ("head",), 0.0),
    "RBHD": ("head", (-0.5, 1, 0.6), ("head",), 0.0),
    "C7": ("neck01", (0, 1, 0.3), ("head", "chest"), 0.0),
    "T10": ("spine03", (0, 1, 0), ("chest", "abdomen"), 0.0),
    "CLAV": ("neck01", (0, -1, -0.3), ("chest",), 0.0),
    "STRN": ("spine01", (0, -1, -0.4), ("chest",), 0.0),
    "RBAK": ("spine01", (-0.6, 1, 0), ("chest",), 0.0),
    "NAVL": ("spine04", (0, -1, 0), ("abdomen", "pelvis"), 0.0),
    "LASI": ("upperleg01.L", (0.2, -1, 0.8), ("pelvis", "abdomen"), 0.0),
    "RASI": ("upperleg01.R", (-0.2, -1, 0.8), ("pelvis", "abdomen"), 0.0),
    "LPSI": ("spine05", (0.3, 1, 0.2), ("pelvis",), 0.0),
    "RPSI": ("spine05", (-0.3, 1, 0.2), ("pelvis",), 0.0),
    **_sided("l"),
    **_sided("r"),
}
MARKER_NAMES: tuple[str, ...] = tuple(MARKER_LAYOUT)


def marker_vertices() -> np.ndarray:
    """(M,) vertex index of every marker of :data:`MARKER_LAYOUT` on the anny body."""
    from scape_sim.subjects import body_model

    model = body_model()
    return np.array([model.surface_vertex(b, d, parts, along) for b, d, parts, along in MARKER_LAYOUT.values()],
                    dtype=np.int64)


@dataclass(frozen=True)
class MocapSettings:
    """Simulated capture. Lengths in metres, times in seconds."""

    noise_sigma: float = 0.002
    slide_sigma: float = 0.004
    slide_tau: float = 0.4
    dropout_rate: float = 0.05
    dropout_frames: tuple[int, int] = (3, 15)

    def validate(self) -> None:
        for k in ("noise_sigma", "slide_sigma", "slide_tau", "dropout_rate"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"mocap {k} must be >= 0, got {v}")
        a, b = self.dropout_frames
        if not (1 <= a <= b):
            raise InputError(f"mocap dropout_frames must be 1 <= min <= max, got {self.dropout_frames}")


def _tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = normals / (np.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12)
    helper = np.where(np.abs(n[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True) + 1e-12
    return t1, np.cross(n, t1)


def simulate_mocap(true_positions: np.ndarray, normals: np.ndarray, fps: float, settings: MocapSettings,
                   rng: np.random.Generator) -> np.ndarray:
    """Observed markers (F, M, 3) with NaN for dropouts, from true skin points (F, M, 3)
    and their surface normals (F, M, 3) (m) at ``fps`` frames per second."""
    settings.validate()
    F, M, _ = true_positions.shape
    t1, t2 = _tangent_basis(normals)
    # skin sliding: AR(1) process with correlation time tau, stationary std slide_sigma
    a = np.exp(-1.0 / (fps * settings.slide_tau)) if settings.slide_tau > 0 else 0.0
    slide = np.zeros((F, M, 2))
    state = rng.normal(0.0, settings.slide_sigma, size=(M, 2))
    for f in range(F):
        state = a * state + np.sqrt(1 - a * a) * rng.normal(0.0, settings.slide_sigma, size=(M, 2))
        slide[f] = state
    obs = true_positions + slide[..., :1] * t1 + slide[..., 1:] * t2
    obs = obs + rng.normal(0.0, settings.noise_sigma, size=obs.shape)
    # dropouts: Poisson starts per marker, each lasting a random number of frames
    p_start = settings.dropout_rate / fps
    lo, hi = settings.dropout_frames
    for m in range(M):
        starts = np.flatnonzero(rng.random(F) < p_start)
        for s in starts:
            obs[s: s + int(rng.integers(lo, hi + 1)), m] = np.nan
    return obs


@dataclass(frozen=True)
class CaptureTruth:
    """GT of a captured sequence (evaluation only): vertices (F, n, 3) m, part rotations
    (F, 16, 3, 3), true marker positions (F, M, 3), marker vertex ids (M,)."""

    motion: str
    fps: float
    vertices: np.ndarray
    part_rotations: np.ndarray
    true_markers: np.ndarray
    marker_vertices: np.ndarray
    phenotype: np.ndarray

    def save(self, path: str | Path) -> None:
        save_npz(path, motion=np.array(self.motion), fps=np.array(self.fps), vertices=self.vertices.astype(np.float32),
                 part_rotations=self.part_rotations, true_markers=self.true_markers,
                 marker_vertices=self.marker_vertices, phenotype=self.phenotype)

    @classmethod
    def load(cls, path: str | Path) -> "CaptureTruth":
        d = load_npz(path, required=("motion", "fps", "vertices", "part_rotations", "true_markers", "marker_vertices"))
        return cls(str(d["motion"]), float(d["fps"]), d["vertices"].astype(np.float64), d["part_rotations"],
                   d["true_markers"], d["marker_vertices"], d["phenotype"])


def capture_motion(motion_name: str, out_dir: str | Path, seed: int = 0, fps: float = 30.0, tissue: float = 1.0,
                   settings: MocapSettings = MocapSettings(), phenotype=None,
                   progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Animate a person through a library motion and capture it with simulated mocap.

    Writes ``OUT/markers.npz`` (what a mocap system gives: noisy, with dropouts), the same as
    ``OUT/markers.csv`` and ``OUT/markers.c3d`` (float C3D in mm), and ``OUT/truth.npz``
    (:class:`CaptureTruth`).
    ``phenotype`` defaults to a person drawn from ``seed`` who is in neither training set.
    ``progress``: optional ``progress(done, total, what)``, done = 0, 1, ..., frames as the body is
    posed frame by frame. Returns a summary dict.
    """
    import trimesh

    from scape_sim.motions import make_motion
    from scape_sim.subjects import body_model, sample_body_phenotypes

    from scape_core.validate import check_memory

    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    motion = make_motion(motion_name, fps)
    model = body_model()
    # every frame's posed vertices are kept (the truth file), about four float64 triples a vertex
    check_memory("--fps", motion.n_frames * model.n_vertices * 3 * 8 * 4,
                 f"{motion.n_frames} frames of a {model.n_vertices}-vertex body")
    if phenotype is None:
        # drawn from its own stream so that it is nobody of the body data set
        phenotype = sample_body_phenotypes(1, np.random.default_rng([seed, 7919]), model.local_change_labels)[0]
    rest = model.rest_shape(phenotype)
    mv = marker_vertices()
    verts, rots, true_m, normals = [], [], [], []
    if progress:
        progress(0, motion.n_frames, "posing the body")
    for f in range(motion.n_frames):
        inst = model.pose(rest, motion.pose(f), tissue, heading_deg=float(motion.heading_deg[f]),
                          offset=tuple(motion.offset[f]))
        verts.append(inst.vertices)
        rots.append(inst.part_rotations)
        true_m.append(inst.vertices[mv])
        vn = trimesh.Trimesh(inst.vertices, model.faces, process=False).vertex_normals
        normals.append(np.asarray(vn)[mv])
        if progress:
            progress(f + 1, motion.n_frames, "posing the body")
    true_m = np.stack(true_m)
    observed = simulate_mocap(true_m, np.stack(normals), fps, settings, rng)
    save_mocap(out_dir / "markers.npz", observed, MARKER_NAMES, fps)
    save_mocap(out_dir / "markers.csv", observed, MARKER_NAMES, fps)
    save_mocap(out_dir / "markers.c3d", observed, MARKER_NAMES, fps)
    CaptureTruth(motion_name, fps, np.stack(verts), np.stack(rots), true_m, mv, phenotype.values()).save(
        out_dir / "truth.npz")
    err = np.linalg.norm(observed - true_m, axis=-1)
    return {"motion": motion_name, "frames": motion.n_frames, "fps": fps, "markers": len(MARKER_NAMES),
            "missing_fraction": float(np.isnan(err).mean()), "marker_error_rms_mm": float(np.sqrt(np.nanmean(err**2)) * 1000)}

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

File format (:func:`save_mocap` / :func:`load_mocap`): an NPZ with ``markers`` float64
(F, M, 3) metres (NaN where a marker is missing), ``names`` (M,) strings and ``fps``; or a
CSV with a header ``frame,NAME.x,NAME.y,NAME.z,...`` and empty cells for missing values.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import atomic_write_text, load_npz, save_npz
from scape_core.validate import check_memory, read_text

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


def save_mocap(path: str | Path, markers: np.ndarray, names: tuple[str, ...] | list[str], fps: float) -> None:
    """Write a marker sequence as NPZ (``.npz``) or CSV (``.csv``), atomically."""
    path = Path(path)
    markers = np.asarray(markers, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[1:] != (len(names), 3):
        raise InputError(f"{path}: markers must be (frames, {len(names)}, 3), got {markers.shape}")
    if path.suffix == ".npz":
        save_npz(path, markers=markers, names=np.array(list(names)), fps=np.array(float(fps)))
    elif path.suffix == ".csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow([f"# fps={fps:g}"])
        w.writerow(["frame"] + [f"{n}.{a}" for n in names for a in "xyz"])
        for f, row in enumerate(markers.reshape(len(markers), -1)):
            w.writerow([f] + ["" if np.isnan(v) else f"{v:.6f}" for v in row])
        atomic_write_text(path, buf.getvalue())
    else:
        raise InputError(f"{path}: unsupported marker file type {path.suffix!r}; allowed: .npz, .csv")


def load_mocap(path: str | Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    """Read a marker sequence: (markers (F, M, 3) m with NaN for missing, names, fps).

    InputError naming the file and the field for: a missing file, a folder, a file that is not
    a readable NPZ / UTF-8 CSV, a missing field or column, ``fps`` that is not a finite number
    > 0, names that are empty, repeated or have control characters, ragged CSV rows, a value
    that is not a number, infinite coordinates, no frames, or no marker seen in any frame (a
    file whose every value is NaN). Gaps (NaN) are allowed."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        markers, names, fps = _read_mocap_npz(path)
    elif suffix == ".csv":
        markers, names, fps = _read_mocap_csv(path)
    else:
        raise InputError(f"{path}: unsupported marker file type {path.suffix!r}; allowed: .npz, .csv")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: fps must be a finite number > 0, got {fps}")
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise InputError(f"{path}: markers must be (frames, markers, 3), got {markers.shape}")
    if markers.shape[1] != len(names):
        raise InputError(f"{path}: markers has {markers.shape[1]} markers, names has {len(names)}")
    if markers.shape[0] == 0 or markers.shape[1] == 0:
        raise InputError(f"{path}: markers: {markers.shape[0]} frames of {markers.shape[1]} markers, expected "
                         f"at least one of each")
    _check_mocap_names(path, names)
    if np.isinf(markers).any():
        raise InputError(f"{path}: marker coordinates must be finite or NaN (missing)")
    if np.isnan(markers).all():
        raise InputError(f"{path}: markers: every value is NaN (no marker seen in any frame)")
    return markers, names, fps


def _check_mocap_names(path: Path, names: tuple[str, ...]) -> None:
    from scape_core.io.markers import marker_name_problem

    for n in names:
        why = marker_name_problem(n)
        if why is not None:
            raise InputError(f"{path}: marker name {n[:60]!r}: {why}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"{path}: marker name(s) {', '.join(repr(n[:60]) for n in dup[:5])} given more than once")


def _read_mocap_npz(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    d = load_npz(path, required=("markers", "names", "fps"))
    m, n, f = d["markers"], d["names"], d["fps"]
    if m.dtype.kind not in "fiu":
        raise InputError(f"{path}: field markers has type {m.dtype}, expected float (frames, markers, 3)")
    if n.ndim != 1 or n.dtype.kind != "U":
        raise InputError(f"{path}: field names: expected a 1-D array of strings, got {n.dtype} {n.shape}")
    if f.size != 1 or f.dtype.kind not in "fiu":
        raise InputError(f"{path}: field fps: expected one number, got {f.dtype} {f.shape}")
    check_memory(f"{path}: field markers", 8.0 * m.size, f"{m.size} marker coordinates")
    return m.astype(np.float64), tuple(str(x) for x in n), float(f.reshape(()))


def _read_mocap_csv(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    text = read_text(path, "mocap CSV file")
    check_memory(str(path), 40.0 * len(text), f"reading a {len(text)}-byte CSV file")
    try:
        rows = [r for r in csv.reader(io.StringIO(text, newline=""))]
    except csv.Error as exc:
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    if len(rows) < 3 or not rows[0] or not rows[0][0].startswith("# fps="):
        raise InputError(f"{path}: expected a first line '# fps=N', a header 'frame,NAME.x,...' and data rows")
    raw = rows[0][0].split("=", 1)[1].strip()
    try:
        fps = float(raw)
    except ValueError:
        raise InputError(f"{path}: line 1: fps {raw[:40]!r} is not a number, expected '# fps=N' with N > 0") from None
    if len(rows[0]) != 1 or not (np.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: line 1: fps must be a finite number > 0, expected '# fps=N', got "
                         f"{','.join(rows[0])[:40]!r}")
    if not rows[1] or rows[1][0] != "frame":
        raise InputError(f"{path}: line 2: header must start with 'frame', then NAME.x, NAME.y, NAME.z per marker")
    header = rows[1][1:]
    bad = len(header) % 3 or any(not h.endswith("." + "xyz"[i % 3]) or h[:-2] != header[i - i % 3][:-2]
                                 for i, h in enumerate(header))
    if bad or not header:
        raise InputError(f"{path}: line 2: header must be frame followed by NAME.x, NAME.y, NAME.z per marker")
    names = tuple(h[:-2] for h in header[::3])
    width = 1 + len(header)
    data = np.empty((len(rows) - 2, len(header)), np.float64)
    for i, r in enumerate(rows[2:]):
        line = i + 3
        if len(r) != width:
            raise InputError(f"{path}: line {line}: {len(r)} values, the header names {width} columns")
        try:
            frame = float(r[0])
            data[i] = [float(v) if v.strip() != "" else np.nan for v in r[1:]]
        except ValueError:
            cell = next((v for v in r if v.strip() != "" and not _is_number(v)), "")
            raise InputError(f"{path}: line {line}: value {cell[:40]!r} is not a number (empty cells are "
                             f"missing values)") from None
        if not (np.isfinite(frame) and frame == int(frame)):
            raise InputError(f"{path}: line {line}: frame {r[0][:40]!r}, expected an integer frame number")
    return data.reshape(len(data), len(names), 3), names, fps


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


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
                   settings: MocapSettings = MocapSettings(), phenotype=None) -> dict:
    """Animate a person through a library motion and capture it with simulated mocap.

    Writes ``OUT/markers.npz`` (what a mocap system gives: noisy, with dropouts),
    ``OUT/markers.csv`` (the same as CSV) and ``OUT/truth.npz`` (:class:`CaptureTruth`).
    ``phenotype`` defaults to a person drawn from ``seed`` who is in neither training set.
    Returns a summary dict.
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
    for f in range(motion.n_frames):
        inst = model.pose(rest, motion.pose(f), tissue, heading_deg=float(motion.heading_deg[f]),
                          offset=tuple(motion.offset[f]))
        verts.append(inst.vertices)
        rots.append(inst.part_rotations)
        true_m.append(inst.vertices[mv])
        vn = trimesh.Trimesh(inst.vertices, model.faces, process=False).vertex_normals
        normals.append(np.asarray(vn)[mv])
    true_m = np.stack(true_m)
    observed = simulate_mocap(true_m, np.stack(normals), fps, settings, rng)
    save_mocap(out_dir / "markers.npz", observed, MARKER_NAMES, fps)
    save_mocap(out_dir / "markers.csv", observed, MARKER_NAMES, fps)
    CaptureTruth(motion_name, fps, np.stack(verts), np.stack(rots), true_m, mv, phenotype.values()).save(
        out_dir / "truth.npz")
    err = np.linalg.norm(observed - true_m, axis=-1)
    return {"motion": motion_name, "frames": motion.n_frames, "fps": fps, "markers": len(MARKER_NAMES),
            "missing_fraction": float(np.isnan(err).mean()), "marker_error_rms_mm": float(np.sqrt(np.nanmean(err**2)) * 1000)}

"""SCAPE animation from a motion-capture marker sequence (the seed's "animation of people").

Given a marker sequence Z (F, M, 3) m (NaN where the mocap system lost a marker) and a model
with a shape space and a marker map (marker name -> template vertex), produce a mesh per frame
with one body shape for the whole sequence. Every frame is a call of the completion solver
(:func:`scape_core.completion.complete`, markers only); this module only decides what each call
is given:

1. **Shape, once per sequence.** ``shape_frames`` well-observed frames (the most markers seen,
   spread over the clip) are completed with a free shape; beta is the mean of their
   coefficients, weighted by each frame's number of observed markers. Every frame is then
   completed with ``fixed_shape = beta``.
2. **Tracking.** Frame t starts from frame t-1's state (part rotations, translation) advanced
   by a constant-velocity prediction (``predict``: R_pred = (R_{t-1} R_{t-2}^T)^a R_{t-1} per part
   and T_pred = T_{t-1} + a (T_{t-1} - T_{t-2}), ``a`` = ``velocity_damping``) and runs only a few
   solver iterations (``tracking``: 3 pose steps with stiff markers, 1 with the completion's
   marker weight), with the completion's ``template_pose_prior`` (a weak pull of every joint toward the
   template's relative pose; 0.01) fixing what the markers leave free (a hand's twist about the
   line through its two markers).
3. **Temporal smoothness at dropouts.** A dropped marker is simply left out of that frame's
   completion (the completion solver takes whatever markers are present). The mesh does not jump
   because the frame starts from the predicted previous pose and moves only as far as the few
   iterations and the remaining markers pull it: the predicted pose acts as the temporal prior.
   Optionally (``fill_missing``) a dropped marker is instead *in-filled* by rigid-body gap
   filling (the motion of its nearest markers since it was last seen, applied to its last
   observation; :func:`fill_missing_markers`) and given to the solver like a measured one. It is
   off by default: when the limb moves fast during a long gap the in-filled marker drifts, and
   the completion solver has one marker weight, so an in-filled marker cannot be trusted less
   than a measured one (``benchmarks/bench_animation.py`` compares both).

Units: metres, seconds. Determinism: no random draws (the completion is deterministic).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from scape_core.completion.complete import complete
from scape_core.completion.marker_map import (
    check_marker_names,
    marker_map_from_model,
    validate_marker_map,
)
from scape_core.completion.settings import CompletionSettings
from scape_core.completion.state import Completion, CompletionState
from scape_core.errors import InputError
from scape_core.geometry.rigid import procrustes
from scape_core.geometry.rotations import rotation_from_twist, twist
from scape_core.io.files import save_npz

log = logging.getLogger(__name__)


#: The per-frame completion settings: few iterations from a predicted start.
TRACKING = CompletionSettings.from_dict({"alternation": {"pose_iterations": 3, "max_iterations": 1, "tolerance": 1e-3},
                                         "weights": {"template_pose_prior": 0.01}})


#: The free-shape completions of the shape frames (and frame 0).
SHAPE = CompletionSettings.from_dict({"weights": {"template_pose_prior": 0.01}})


@dataclass(frozen=True)
class AnimationSettings:
    """Settings of :func:`animate`.

    shape_frames: frames completed with a free shape to estimate beta (0: the mean shape);
    shape_settings: the completion settings for those frames (the completion defaults);
    tracking: completion settings for every frame (from the previous frame's state);
    predict: constant-velocity prediction of the start state; velocity_damping a in [0, 1];
    fill_missing: in-fill dropped markers (module docstring); fill_neighbors: neighbours used;
    min_markers: frame 0 (and the shape frames) need at least this many observed markers."""

    shape_frames: int = 3
    shape_settings: CompletionSettings = SHAPE
    tracking: CompletionSettings = TRACKING
    predict: bool = True
    velocity_damping: float = 0.8
    fill_missing: bool = False
    fill_neighbors: int = 3
    fill_rigid: bool = False
    min_markers: int = 8

    def validate(self) -> None:
        if self.shape_frames < 0:
            raise InputError(f"shape_frames must be >= 0, got {self.shape_frames}")
        if not 0.0 <= self.velocity_damping <= 1.0:
            raise InputError(f"velocity_damping must be in [0, 1], got {self.velocity_damping}")
        if self.fill_neighbors < 1:
            raise InputError(f"fill_neighbors must be >= 1, got {self.fill_neighbors}")
        if self.min_markers < 3:
            raise InputError(f"min_markers must be >= 3, got {self.min_markers}")


@dataclass(frozen=True, eq=False)
class Animation:
    """The result of :func:`animate`.

    vertices (F, n, 3) m float64, faces (m, 3); shape (d,) the sequence's beta (None without a
    shape model); states: one CompletionState per frame; fps; diagnostics: dict with per-frame
    arrays (``marker_residual_mm`` (F,) mean over the observed markers, ``observed`` (F,) markers
    seen, ``filled`` (F,) markers in-filled, ``iterations`` (F,), ``frame_seconds`` (F,)) and
    ``shape_frames`` (frame ids used for beta), ``warnings``; seconds: wall time in total
    (``diagnostics["shape_seconds"]`` of it for the shape estimate)."""

    vertices: np.ndarray
    faces: np.ndarray
    shape: np.ndarray | None
    states: tuple
    fps: float
    diagnostics: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def n_frames(self) -> int:
        return int(len(self.vertices))

    @property
    def frames_per_second(self) -> float:
        """Frames animated per wall-clock second (shape estimate included)."""
        return self.n_frames / max(self.seconds, 1e-12)

    def save(self, path: Any) -> None:
        """NPZ: vertices (F, n, 3) float32 m, faces (m, 3) int32, fps, shape (d,) (empty if none)."""
        save_npz(path, vertices=self.vertices.astype(np.float32), faces=self.faces.astype(np.int32),
                 fps=np.array(float(self.fps)),
                 shape=np.zeros(0) if self.shape is None else np.asarray(self.shape, np.float64),
                 marker_residual_mm=np.asarray(self.diagnostics.get("marker_residual_mm", np.zeros(0))))


def check_marker_sequence(markers: Any, names: Sequence[str], marker_map: dict[str, int]
                          ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Validate markers (F, M, 3) m (NaN = missing) against ``names`` (M,) and the marker map.

    Returns (markers float64, names, vertex ids (M,)). InputError on a bad shape, infinite
    values, duplicate or unknown names, or an all-missing sequence."""
    Z = np.asarray(markers, dtype=np.float64) if not isinstance(markers, np.ndarray) else markers.astype(np.float64)
    if Z.ndim != 3 or Z.shape[2] != 3 or Z.shape[0] < 1 or Z.shape[1] < 1:
        raise InputError(f"markers must be (frames, markers, 3) with at least one of each, got {Z.shape}")
    names = [str(n) for n in names]
    if len(names) != Z.shape[1]:
        raise InputError(f"{len(names)} marker names for {Z.shape[1]} marker columns")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"duplicate marker name(s): {', '.join(dup[:8])}")
    if np.isinf(Z).any():
        raise InputError("marker coordinates must be finite or NaN (missing)")
    check_marker_names(names, marker_map)
    # a marker with some but not all coordinates NaN is missing
    Z = np.where(np.isnan(Z).any(axis=2, keepdims=True), np.nan, Z)
    if np.isnan(Z).all():
        raise InputError("every marker is missing in every frame")
    return Z, names, np.array([marker_map[n] for n in names], np.int64)


def choose_shape_frames(observed: np.ndarray, k: int, min_markers: int) -> np.ndarray:
    """Up to ``k`` frame ids with the most observed markers, spread over the clip: the clip is
    cut into k equal spans and the best-observed frame of each span is taken (observed (F,)
    counts). Frames with fewer than ``min_markers`` are never chosen."""
    F = len(observed)
    if k <= 0:
        return np.zeros(0, np.int64)
    out = []
    for span in np.array_split(np.arange(F), min(k, F)):
        if len(span) == 0:
            continue
        f = int(span[np.argmax(observed[span])])
        if observed[f] >= min_markers:
            out.append(f)
    return np.asarray(out, np.int64)


def predict_state(prev: CompletionState, prev2: CompletionState | None, damping: float) -> CompletionState:
    """Constant-velocity prediction: per part R = exp(a log(R1 R2^T)) R1, T = T1 + a (T1 - T2)."""
    if prev2 is None or damping <= 0:
        return prev
    R1, R2 = np.asarray(prev.part_rotations), np.asarray(prev2.part_rotations)
    D = R1 @ np.swapaxes(R2, 1, 2)                                       # (L, 3, 3) world-frame step
    Dp = rotation_from_twist(damping * twist(D))
    T1, T2 = np.asarray(prev.translation), np.asarray(prev2.translation)
    return CompletionState(Dp @ R1, prev.shape, T1 + damping * (T1 - T2))


def neighbour_table(X: np.ndarray) -> np.ndarray:
    """For marker template positions X (M, 3): (M, M-1) the other markers sorted by distance."""
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    np.fill_diagonal(D, np.inf)
    return np.argsort(D, axis=1)[:, :-1]


def fill_missing_markers(Z: np.ndarray, Zref: np.ndarray, ref_frame: np.ndarray, neighbours: np.ndarray, k: int,
                         min_spread: float = 0.02, rigid: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Rigid-body gap filling of the missing markers of one frame.

    Z (M, 3) this frame's observations (NaN = missing); Zref (F0, M, 3) earlier observations
    with ``ref_frame`` (M,) the index into Zref of each marker's last observation (-1: never
    seen); neighbours (M, M-1) from :func:`neighbour_table`. A missing marker i that was last
    seen in frame r takes the rigid motion (Procrustes) that carries its ``k`` nearest markers
    observed both in r and now from their frame-r to their current positions, applied to its
    own frame-r position; when those neighbours are fewer than 3 or nearly collinear (second
    singular value of their centred positions below ``min_spread`` / 3 m per marker), only
    their mean displacement (always, with ``rigid`` False). Both ends are measurements, so errors do not compound over a long
    gap. Returns (filled Z (M, 3), boolean (M,) which were filled)."""
    miss = np.isnan(Z).any(axis=1)
    out = Z.copy()
    filled = np.zeros(len(Z), bool)
    if not miss.any() or miss.all():
        return out, filled
    obs = ~miss
    for i in np.flatnonzero(miss):
        r = int(ref_frame[i])
        if r < 0:
            continue
        zr = Zref[r]
        ok = obs & ~np.isnan(zr).any(axis=1)
        nb = neighbours[i][ok[neighbours[i]]][:k]
        if len(nb) == 0:
            continue
        A, B = zr[nb], Z[nb]
        if rigid and len(nb) >= 3 and np.linalg.svd(A - A.mean(0), compute_uv=False)[1] / np.sqrt(len(nb)) > min_spread / 3:
            R, t = procrustes(A, B)
            out[i] = R @ zr[i] + t
        else:
            out[i] = zr[i] + (B - A).mean(axis=0)
        filled[i] = True
    return out, filled


def _frame_markers(Z: np.ndarray, names: list[str], use: np.ndarray) -> dict[str, np.ndarray]:
    return {names[j]: Z[j] for j in np.flatnonzero(use)}


def animate(model: Any, markers: Any, names: Sequence[str], fps: float,
            settings: AnimationSettings = AnimationSettings(), *, marker_map: dict[str, int] | None = None,
            progress: Callable[[int, int, str], None] | None = None) -> Animation:
    """Animate ``model`` from a marker sequence.

    model: a ScapeModel (ideally with a shape space; without one the template's shape is used);
    markers (F, M, 3) m, NaN = missing; names (M,) marker names (must be in the marker map:
    ``marker_map`` or the model's stored one); fps > 0. ``progress``: optional
    ``progress(done, total, what)``, done = 0, 1, ..., total over the shape frames' completions and
    then every frame (total = shape frames + frames; ``what`` names the one then running, "done"
    at the end). Returns an :class:`Animation`. Raises InputError on bad input
    (shape, names, too few markers in frame 0). See the module docstring for the method."""
    t_start = time.perf_counter()
    settings.validate()
    if not np.isfinite(fps) or fps <= 0:
        raise InputError(f"fps must be > 0, got {fps}")
    mm = validate_marker_map(marker_map, model.n_vertices) if marker_map is not None else marker_map_from_model(model)
    Z, names, vids = check_marker_sequence(markers, names, mm)
    local_map = {n: int(v) for n, v in zip(names, vids)}
    nF, M = Z.shape[:2]
    observed = (~np.isnan(Z).any(axis=2))                                  # (F, M)
    n_obs = observed.sum(axis=1)
    if n_obs[0] < settings.min_markers:
        raise InputError(f"frame 0 has {int(n_obs[0])} observed marker(s): animation needs at least "
                         f"{settings.min_markers} to start")
    warnings: list[str] = []

    # ---- 1. shape -----------------------------------------------------------------------
    beta = None
    shape_ids = np.zeros(0, np.int64)
    shape_results: dict[int, Completion] = {}
    if model.has_shape_model and settings.shape_frames > 0:
        shape_ids = choose_shape_frames(n_obs, settings.shape_frames, settings.min_markers)
    n_steps = len(shape_ids) + nF

    def step(done: int) -> None:
        if progress:
            progress(done, n_steps, f"shape from frame {int(shape_ids[done])}" if done < len(shape_ids) else
                     f"frame {done - len(shape_ids) + 1} of {nF}" if done < n_steps else "done")

    step(0)
    if model.has_shape_model and settings.shape_frames > 0:
        betas, wts = [], []
        for i, f in enumerate(shape_ids):
            c = complete(model, _frame_markers(Z[f], names, observed[f]), marker_map=local_map,
                         settings=settings.shape_settings)
            shape_results[int(f)] = c
            betas.append(c.shape)
            wts.append(float(n_obs[f]))
            step(i + 1)
        beta = np.average(np.stack(betas), axis=0, weights=np.asarray(wts))
    elif model.has_shape_model:
        beta = np.zeros(len(model.shape_basis))
    else:
        warnings.append("the model has no shape space: the template's body shape is used")
    t_shape = time.perf_counter() - t_start

    # ---- 2./3. tracking -----------------------------------------------------------------
    neighbours = neighbour_table(model.template_vertices[vids])
    V = np.empty((nF, model.n_vertices, 3))
    states: list[CompletionState] = []
    resid = np.full(nF, np.nan)
    filled_n = np.zeros(nF, np.int64)
    iters = np.zeros(nF, np.int64)
    secs = np.zeros(nF)
    last_seen = np.full(M, -1, np.int64)       # frame of each marker's last observation
    for f in range(nF):
        tf = time.perf_counter()
        Zf = Z[f]
        use = observed[f].copy()
        if f > 0 and settings.fill_missing:
            Zf, filled = fill_missing_markers(Zf, Z, last_seen, neighbours, settings.fill_neighbors,
                                              rigid=settings.fill_rigid)
            use |= filled
            filled_n[f] = int(filled.sum())
        last_seen[observed[f]] = f
        if use.sum() < 3:
            raise InputError(f"frame {f}: only {int(use.sum())} usable marker(s)")
        if f == 0:
            init = None
            if 0 in shape_results:              # frame 0 already solved with a free shape: start there
                init = shape_results[0].state
            c = complete(model, _frame_markers(Zf, names, use), marker_map=local_map, init=init,
                         fixed_shape=beta, settings=settings.shape_settings if init is None else settings.tracking)
        else:
            init = states[-1]
            if settings.predict and f > 1:
                init = predict_state(states[-1], states[-2], settings.velocity_damping)
            c = complete(model, _frame_markers(Zf, names, use), marker_map=local_map, init=init,
                         fixed_shape=beta, settings=settings.tracking)
        V[f] = c.vertices
        states.append(c.state)
        r = np.linalg.norm(c.vertices[vids[observed[f]]] - Z[f][observed[f]], axis=1)
        resid[f] = float(r.mean() * 1e3) if len(r) else np.nan
        iters[f] = int(c.diagnostics.get("iterations", 0))
        secs[f] = time.perf_counter() - tf
        step(len(shape_ids) + f + 1)
    total = time.perf_counter() - t_start
    if np.nanmax(resid) > 30.0:
        warnings.append(f"markers poorly explained in some frames (max mean residual {np.nanmax(resid):.0f} mm)")
    diag = {"marker_residual_mm": resid, "observed": n_obs, "filled": filled_n, "iterations": iters,
            "frame_seconds": secs, "shape_frames": shape_ids, "shape_seconds": t_shape,
            "tracking_fps": float(nF / max(secs.sum(), 1e-12)), "warnings": warnings}
    for w in warnings:
        log.warning("animation: %s", w)
    log.info("animated %d frames in %.1f s (%.2f frames/s; shape %.1f s)", nF, total, nF / max(total, 1e-12), t_shape)
    return Animation(V, np.asarray(model.faces), None if beta is None else np.asarray(beta), tuple(states),
                     float(fps), diag, total)

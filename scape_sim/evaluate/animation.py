"""Evaluation of an animation against the GT sequence, and the linear-blend-skinning baseline.

* :func:`evaluate_animation`: per-frame per-vertex error (mean, 95th percentile) of the animated
  mesh sequence against the GT (F, n, 3), and frame-to-frame jump statistics: for every frame t
  the max vertex displacement ``max_v |V_t - V_{t-1}|`` of the result vs that of the GT, with
  the frames where the set of observed markers changes (a dropout begins or ends) singled out.
* :func:`lbs_baseline`: the template skinned with soft part weights (the model's per-vertex
  part labels, smoothed over the surface by ``smooth_iterations`` rounds of neighbour averaging),
  driven per frame by per-part rigid transforms fitted by Procrustes to the markers on the part
  (a part with fewer than 3 observed markers uses the markers of its skeleton neighbours too;
  with still fewer than 3, its previous frame's transform). Same marker input as SCAPE.
* :func:`plot_errors`: error over time (PNG) for SCAPE and the baseline, dropouts marked.

GT is read here only (the firewall): ``truth`` is a :class:`scape_sim.mocap.CaptureTruth` or a
(F, n, 3) array. Units: metres in, millimetres in every reported figure.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from scape_core.errors import InputError
from scape_core.geometry.rigid import procrustes


def _truth_vertices(truth: Any) -> np.ndarray:
    V = truth.vertices if hasattr(truth, "vertices") else truth
    V = np.asarray(V, np.float64)
    if V.ndim != 3 or V.shape[2] != 3:
        raise InputError(f"truth vertices must be (frames, n, 3), got {V.shape}")
    return V


def dropout_frames(markers: np.ndarray) -> np.ndarray:
    """Frame ids t >= 1 where the set of observed markers differs from frame t-1's
    (markers (F, M, 3), NaN = missing)."""
    obs = ~np.isnan(np.asarray(markers)).any(axis=2)
    return np.flatnonzero((obs[1:] != obs[:-1]).any(axis=1)) + 1


def frame_jumps(V: np.ndarray) -> np.ndarray:
    """(F,) max vertex displacement m from the previous frame (0 for frame 0): V (F, n, 3)."""
    out = np.zeros(len(V))
    if len(V) > 1:
        out[1:] = np.linalg.norm(np.diff(V, axis=0), axis=2).max(axis=1)
    return out


def _seq_metrics(V: np.ndarray, G: np.ndarray, drop: np.ndarray) -> dict:
    e = np.linalg.norm(V - G, axis=2)                                     # (F, n)
    mean_f = e.mean(axis=1) * 1e3
    p95_f = np.percentile(e, 95, axis=1) * 1e3
    jr, jg = frame_jumps(V) * 1e3, frame_jumps(G) * 1e3
    excess = jr - jg                                                      # mm beyond the GT motion
    ratio = jr[1:] / np.maximum(jg[1:], 1e-6) if len(V) > 1 else np.zeros(0)
    d = drop[(drop >= 1) & (drop < len(V))]
    return {
        "per_frame_mean_mm": mean_f, "per_frame_p95_mm": p95_f, "jump_mm": jr, "gt_jump_mm": jg,
        "mean_mm": float(mean_f.mean()), "p95_mm": float(p95_f.mean()), "max_frame_mean_mm": float(mean_f.max()),
        "max_jump_ratio": float(ratio.max()) if len(ratio) else 0.0,
        "max_jump_excess_mm": float(excess[1:].max()) if len(V) > 1 else 0.0,
        "dropout_frames": int(len(d)),
        "dropout_max_jump_ratio": float((jr[d] / np.maximum(jg[d], 1e-6)).max()) if len(d) else float("nan"),
        "dropout_max_jump_excess_mm": float(excess[d].max()) if len(d) else float("nan"),
        "dropout_frames_exceeding_gt": int((jr[d] > jg[d]).sum()) if len(d) else 0,
    }


def evaluate_animation(anim_vertices: np.ndarray, truth: Any, lbs_vertices: np.ndarray | None = None,
                       markers: np.ndarray | None = None) -> dict:
    """Metrics of an animated sequence (F, n, 3) m against the GT (``truth``: CaptureTruth or
    (F, n, 3)). ``markers`` (F, M, 3) with NaN (the input) locate the dropout frames.

    Returns {"scape": metrics, "lbs": metrics or None, "dropout_frames": (D,) ids,
    "n_frames": F}; each metrics dict holds per-frame arrays ``per_frame_mean_mm``,
    ``per_frame_p95_mm``, ``jump_mm``, ``gt_jump_mm`` (F,) and the scalars ``mean_mm`` (mean over
    frames of the per-frame mean), ``p95_mm`` (mean over frames of the per-frame p95),
    ``max_frame_mean_mm``, ``max_jump_ratio`` (max over frames of result jump / GT jump),
    ``max_jump_excess_mm``, and the same at dropout frames (``dropout_*``)."""
    G = _truth_vertices(truth)
    V = np.asarray(anim_vertices, np.float64)
    if V.shape != G.shape:
        raise InputError(f"animation {V.shape} and truth {G.shape} differ in frames or vertices")
    drop = dropout_frames(markers) if markers is not None else np.zeros(0, np.int64)
    out = {"scape": _seq_metrics(V, G, drop), "lbs": None, "dropout_frames": drop, "n_frames": int(len(V))}
    if lbs_vertices is not None:
        L = np.asarray(lbs_vertices, np.float64)
        if L.shape != G.shape:
            raise InputError(f"LBS sequence {L.shape} and truth {G.shape} differ")
        out["lbs"] = _seq_metrics(L, G, drop)
    return out


def summary(metrics: dict) -> dict:
    """The scalar part of :func:`evaluate_animation`'s result (JSON-friendly)."""
    def scal(m):
        return None if m is None else {k: v for k, v in m.items() if not isinstance(v, np.ndarray)}

    return {"n_frames": metrics["n_frames"], "dropout_frames": [int(x) for x in metrics["dropout_frames"]],
            "scape": scal(metrics["scape"]), "lbs": scal(metrics["lbs"])}


# ---------------------------------------------------------------------------------------------
# Linear blend skinning baseline
# ---------------------------------------------------------------------------------------------


def vertex_part_weights(model: Any, smooth_iterations: int = 10) -> np.ndarray:
    """(n, L) soft skinning weights: per-vertex part votes of the model's face parts, smoothed by
    ``smooth_iterations`` rounds of uniform neighbour averaging over the mesh, rows summing to 1."""
    n, L, F = model.n_vertices, model.n_parts, np.asarray(model.faces)
    W = np.zeros((n, L))
    np.add.at(W, (F.ravel(), np.repeat(np.asarray(model.face_parts), 3)), 1.0)
    W /= W.sum(axis=1, keepdims=True)
    i = np.concatenate([F[:, 0], F[:, 1], F[:, 2], F[:, 1], F[:, 2], F[:, 0]])
    j = np.concatenate([F[:, 1], F[:, 2], F[:, 0], F[:, 0], F[:, 1], F[:, 2]])
    A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    A.data[:] = 1.0
    A = A + sp.identity(n, format="csr")
    A = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
    for _ in range(smooth_iterations):
        W = A @ W
    return W / W.sum(axis=1, keepdims=True)


def lbs_baseline(model: Any, markers: np.ndarray, names: list[str], marker_map: dict[str, int],
                 smooth_iterations: int = 10) -> np.ndarray:
    """LBS of the model's template driven by markers (F, M, 3) m (NaN = missing): (F, n, 3) m.

    Per frame and part l: rigid (R_l, t_l) by Procrustes from the template positions of the
    markers on the part to their observations (part = the majority part of the marker vertex's
    faces); with < 3 observed, the markers on l, its parent and its children; still < 3: the
    previous frame's transform (frame 0: the global Procrustes of all markers). Vertices
    v = sum_l w_l (R_l x + t_l) with :func:`vertex_part_weights`."""
    X = np.asarray(model.template_vertices, np.float64)
    Z = np.asarray(markers, np.float64)
    vids = np.array([marker_map[n] for n in names], np.int64)
    W = vertex_part_weights(model, smooth_iterations)
    L = model.n_parts
    counts = np.zeros((model.n_vertices, L))
    np.add.at(counts, (np.asarray(model.faces).ravel(), np.repeat(np.asarray(model.face_parts), 3)), 1.0)
    mpart = counts.argmax(axis=1)[vids]
    parent = np.asarray(model.part_parent)
    nbrs = [{l} | {int(parent[l])} - {-1} | set(np.flatnonzero(parent == l).tolist()) for l in range(L)]
    Xm = X[vids]
    out = np.empty((len(Z),) + X.shape)
    Rprev = np.tile(np.eye(3), (L, 1, 1))
    tprev = np.zeros((L, 3))
    for f in range(len(Z)):
        obs = ~np.isnan(Z[f]).any(axis=1)
        if f == 0 and obs.sum() >= 3:
            Rg, tg = procrustes(Xm[obs], Z[f][obs])
            Rprev[:], tprev[:] = Rg, tg
        R, t = Rprev.copy(), tprev.copy()
        for l in range(L):
            sel = obs & (mpart == l)
            if sel.sum() < 3:
                sel = obs & np.isin(mpart, list(nbrs[l]))
            if sel.sum() >= 3:
                R[l], t[l] = procrustes(Xm[sel], Z[f][sel])
        # v = sum_l w_l (R_l x + t_l)
        P = np.einsum("lab,nb->nla", R, X) + t[None]                     # (n, L, 3)
        out[f] = np.einsum("nl,nla->na", W, P)
        Rprev, tprev = R, t
    return out


# ---------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------


def plot_errors(metrics: dict, path: str | Path, fps: float = 30.0, title: str = "") -> None:
    """PNG: per-frame mean and p95 error (mm) of SCAPE (and LBS) over time, and the per-frame
    max vertex jump vs the GT's; dropout frames as vertical lines."""
    from scape_sim.render import agg_figure

    s, b = metrics["scape"], metrics["lbs"]
    t = np.arange(metrics["n_frames"]) / fps
    fig = agg_figure((7, 5))
    ax = fig.subplots(2, 1, sharex=True)
    ax[0].plot(t, s["per_frame_mean_mm"], "C0-", label="SCAPE mean")
    ax[0].plot(t, s["per_frame_p95_mm"], "C0--", label="SCAPE p95")
    if b is not None:
        ax[0].plot(t, b["per_frame_mean_mm"], "C1-", label="LBS mean")
        ax[0].plot(t, b["per_frame_p95_mm"], "C1--", label="LBS p95")
    ax[0].set_ylabel("vertex error (mm)")
    ax[0].legend(fontsize=7, ncol=2)
    ax[1].plot(t, s["jump_mm"], "C0-", label="SCAPE max jump")
    ax[1].plot(t, s["gt_jump_mm"], "k-", lw=0.8, label="GT max jump")
    ax[1].set_ylabel("frame-to-frame (mm)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend(fontsize=7)
    for a in ax:
        for d in metrics["dropout_frames"]:
            a.axvline(d / fps, color="r", lw=0.4, alpha=0.4)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)

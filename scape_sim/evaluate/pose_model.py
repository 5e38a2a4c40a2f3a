"""Evaluation of the skeleton and the SCAPE pose model against ground truth, with baselines.

- :func:`skeleton_agreement`: the share of triangles whose recovered part matches the GT part,
  after matching part ids one-to-one (Hungarian, :func:`scipy.optimize.linear_sum_assignment`
  on the confusion matrix), overall and per GT part (recall of each GT part).
- :func:`evaluate_pose_model`: train on the pose data set minus held-out poses; on each held-out
  pose, per-vertex error (mean, 95th percentile, per GT part) of (a) SCAPE, (b) rigid parts
  (Q = I), (c) linear blend skinning (LBS) of the template with weights fitted to the training
  poses. All three get the held-out mesh's own part motions from Procrustes (the ``fit``) and are
  compared after the global anchor (vertex-mean) alignment.

Only this package reads :class:`scape_sim.subjects.DatasetTruth`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from scape_core.errors import InputError
from scape_core.model.scape_model import (
    PoseLearningSettings,
    ScapeModel,
    fit_pose,
    learn_pose_model,
)
from scape_core.model.registered_meshes import load_registered_meshes
from scape_core.model.skeleton import part_motions
from scape_core.geometry.mesh import vertex_labels

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Skeleton vs GT parts
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SkeletonAgreement:
    """overall: share of triangles in matched parts; per_part: GT part name -> share of its
    triangles in its matched recovered part; mapping: GT part name -> recovered part id (-1: none)."""

    overall: float
    per_part: dict[str, float]
    mapping: dict[str, int]


def skeleton_agreement(pred: np.ndarray, gt: np.ndarray, part_names: tuple[str, ...] | None = None) -> SkeletonAgreement:
    """Agreement of recovered triangle parts ``pred`` (m,) with GT parts ``gt`` (m,) (Hungarian matching)."""
    from scape_sim.subjects import PARTS

    names = PARTS if part_names is None else part_names
    pred = np.asarray(pred, np.int64)
    gt = np.asarray(gt, np.int64)
    Lp, Lg = int(pred.max()) + 1, max(int(gt.max()) + 1, len(names))
    C = np.zeros((Lp, Lg))
    np.add.at(C, (pred, gt), 1.0)
    r, c = linear_sum_assignment(-C)
    mapping = {names[g]: -1 for g in range(Lg)}
    per = {names[g]: 0.0 for g in range(Lg)}
    gsize = C.sum(axis=0)
    for p, g in zip(r, c):
        mapping[names[g]] = int(p)
        per[names[g]] = float(C[p, g] / gsize[g]) if gsize[g] else float("nan")
    return SkeletonAgreement(float(C[r, c].sum() / len(gt)), per, mapping)


# ---------------------------------------------------------------------------------------------
# Linear blend skinning baseline
# ---------------------------------------------------------------------------------------------


def lbs_candidates(model: ScapeModel) -> np.ndarray:
    """(n, C) candidate parts of every vertex: its own part (majority of its triangles) and the
    parts adjacent in the kinematic tree, padded with -1."""
    L = model.n_parts
    vp = vertex_labels(model.faces, model.face_parts, model.n_vertices, L)
    nb = [[l] for l in range(L)]
    for p, c in zip(model.joint_parent, model.joint_child):
        nb[p].append(int(c))
        nb[c].append(int(p))
    C = max(len(x) for x in nb)
    table = np.full((L, C), -1, np.int64)
    for l, x in enumerate(nb):
        table[l, :len(x)] = x
    return table[vp]


def fit_lbs_weights(X: np.ndarray, Ys: np.ndarray, R: np.ndarray, t: np.ndarray, cand: np.ndarray,
                    ridge: float = 1e-8, active_set_rounds: int = 6) -> np.ndarray:
    """Per-vertex LBS weights (n, C) over candidate parts ``cand`` (n, C) (-1 = none), fitted to the
    training instances Ys (N, n, 3) m with their part motions R (N, L, 3, 3), t (N, L, 3) m:
    min sum_i ||sum_c w_c (R_c x + t_c) - y||^2, sum_c w_c = 1, w >= 0 (batched KKT solves with an
    active set; ``ridge`` m^2 keeps the systems regular)."""
    n, C = cand.shape
    cs = np.where(cand < 0, 0, cand)
    P = np.empty(Ys.shape[:2] + (C, 3))                               # (N, n, C, 3)
    for c in range(C):  # C <= 1 + max tree degree (a handful)
        P[:, :, c] = np.einsum("ivab,vb->iva", R[:, cs[:, c]], X) + t[:, cs[:, c]]
    G = np.einsum("ivca,ivda->vcd", P, P)
    g = np.einsum("ivca,iva->vc", P, Ys)
    active = cand >= 0
    w = np.zeros((n, C))
    for _ in range(active_set_rounds):
        K = np.zeros((n, C + 1, C + 1))
        Gm = np.where(active[:, :, None] & active[:, None, :], G, 0.0)
        K[:, :C, :C] = Gm + np.where(active, ridge, 1.0)[:, :, None] * np.eye(C)
        K[:, :C, C] = active
        K[:, C, :C] = active
        rhs = np.concatenate([np.where(active, g, 0.0), np.ones((n, 1))], axis=1)
        sol = np.linalg.solve(K, rhs[..., None])[..., 0]
        w = np.where(active, sol[:, :C], 0.0)
        neg = active & (w < 0)
        if not neg.any():
            break
        # drop the most negative weight of each offending vertex
        worst = np.argmin(np.where(active, w, np.inf), axis=1)
        rows = np.flatnonzero(neg.any(axis=1))
        active[rows, worst[rows]] = False
    w = np.clip(w, 0.0, None)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return w


def chain_translations(model: ScapeModel, R: np.ndarray, t_root: np.ndarray) -> np.ndarray:
    """Part translations (..., L, 3) m implied by rotations R (..., L, 3, 3), the root's translation
    (..., 3) and the skeleton's joint centres: each child turns about its joint, so
    t_child = t_parent + (R_parent - R_child) c_joint. This drives LBS with the same pose
    information SCAPE gets (rotations and a global placement)."""
    t = np.zeros(R.shape[:-1])
    t[..., model.root, :] = t_root
    for j in range(model.n_joints):  # parents first (J ~ 15)
        p, c = model.joint_parent[j], model.joint_child[j]
        q = model.joint_centres[j]
        t[..., c, :] = t[..., p, :] + np.einsum("...ab,b->...a", R[..., p, :, :] - R[..., c, :, :], q)
    return t


def lbs_vertices(X: np.ndarray, R: np.ndarray, t: np.ndarray, cand: np.ndarray, w: np.ndarray) -> np.ndarray:
    """LBS vertices (n, 3) m for one instance's part motions R (L, 3, 3), t (L, 3)."""
    cs = np.where(cand < 0, 0, cand)
    P = np.einsum("vcab,vb->vca", R[cs], X) + t[cs]
    return np.einsum("vc,vca->va", w, P)


# ---------------------------------------------------------------------------------------------
# The held-out evaluation
# ---------------------------------------------------------------------------------------------


def _stats(err: np.ndarray, vparts: np.ndarray, names: tuple[str, ...]) -> dict:
    """err (P, n) m -> mean / p95 / max in mm, per GT part mean in mm."""
    return {
        "mean_mm": float(err.mean() * 1e3),
        "p95_mm": float(np.percentile(err, 95) * 1e3),
        "max_mm": float(err.max() * 1e3),
        "per_part_mean_mm": {names[l]: float(err[:, vparts == l].mean() * 1e3) for l in range(len(names))
                             if (vparts == l).any()},
    }


def heldout_split(n_poses: int, n_heldout: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) pose indices; pose 0 (the template) is always in training."""
    if n_heldout < 1 or n_heldout > n_poses - 1:
        raise InputError(f"held-out poses must be in [1, {n_poses - 1}], got {n_heldout}")
    rng = np.random.default_rng(seed)
    held = np.sort(rng.choice(np.arange(1, n_poses), size=n_heldout, replace=False))
    return np.setdiff1d(np.arange(n_poses), held), held


def evaluate_pose_model(data_dir: str | Path, n_heldout: int = 10, seed: int = 0,
                        settings: PoseLearningSettings = PoseLearningSettings(),
                        progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Learn on ``data_dir``/pose minus ``n_heldout`` poses and evaluate (module docstring).

    Returns a JSON-able report: split, skeleton agreement (overall, per part), errors of
    scape / rigid / lbs on the held-out poses (and scape on the training poses), timings (s).
    ``progress``: optional ``progress(done, total, what)`` over the learning's 3 steps, the LBS
    baselines and each held-out pose."""
    from scape_sim.parts import vertex_parts
    from scape_sim.subjects import PARTS, DatasetTruth

    data_dir = Path(data_dir)
    truth = DatasetTruth.load(data_dir / "truth" / "pose.npz")
    X, F, Ys, names = load_registered_meshes(data_dir / "pose", data_dir / "pose" / "pose_000.ply")
    train, held = heldout_split(len(Ys), n_heldout, seed)
    n_steps = 3 + 1 + len(held)

    def step(done: int, what: str) -> None:
        if progress:
            progress(done, n_steps, what)

    t0 = time.perf_counter()
    model = learn_pose_model(X, F, Ys[train], settings,
                             progress=lambda done, _, what: step(done, what if done < 3 else "LBS baselines"))
    t_learn = time.perf_counter() - t0
    agree = skeleton_agreement(model.face_parts, truth.face_parts)
    vparts = vertex_parts(F, truth.face_parts, len(X))

    # LBS weights from the training poses' part motions: (c) driven like SCAPE by the part
    # rotations and the skeleton's joints (chain translations); (c') an oracle variant that also
    # gets every part's Procrustes translation on the target mesh (more than a pose).
    t0 = time.perf_counter()
    Rtr, ttr = part_motions(X, Ys[train], F, model.face_parts, model.n_parts)
    cand = lbs_candidates(model)
    tch = chain_translations(model, Rtr, ttr[:, model.root])
    W = fit_lbs_weights(X, Ys[train], Rtr, tch, cand)
    W_or = fit_lbs_weights(X, Ys[train], Rtr, ttr, cand)
    t_lbs = time.perf_counter() - t0

    model.solver  # factor once (timed apart from synthesis)
    errs = {"scape": [], "rigid": [], "lbs": [], "lbs_oracle_t": []}
    t_syn = 0.0
    for k, i in enumerate(held):
        step(4 + k, f"held-out pose {names[i]}")
        Y = Ys[i]
        t1 = time.perf_counter()
        fs = fit_pose(model, Y)
        t_syn += time.perf_counter() - t1
        errs["scape"].append(fs.errors)
        errs["rigid"].append(fit_pose(model, Y, pose_deformation=False).errors)
        R, t = part_motions(X, Y, F, model.face_parts, model.n_parts)
        for key, tt, ww in (("lbs", chain_translations(model, R, t[model.root]), W), ("lbs_oracle_t", t, W_or)):
            V = lbs_vertices(X, R, tt, cand, ww)
            V += Y.mean(axis=0) - V.mean(axis=0)
            errs[key].append(np.linalg.norm(V - Y, axis=1))
    step(n_steps, "done")
    train_err = np.stack([fit_pose(model, Ys[i]).errors for i in train])
    # part rotations (Procrustes, from the template) vs GT: R_gt^i (R_gt^0)^T, matched parts
    from scape_core.geometry.rotations import rotation_angle

    Rall, _ = part_motions(X, Ys, F, model.face_parts, model.n_parts)
    Rgt = truth.part_rotations
    Rgt_rel = np.einsum("iab,icb->iac", Rgt.reshape(-1, 3, 3), np.repeat(Rgt[:1], len(Ys), 0).reshape(-1, 3, 3))
    Rgt_rel = Rgt_rel.reshape(Rgt.shape)
    rot_err = {}
    for g, name in enumerate(PARTS):
        p = agree.mapping.get(name, -1)
        if p >= 0:
            ang = np.degrees(rotation_angle(np.einsum("iba,ibc->iac", Rall[:, p], Rgt_rel[:, g])))
            rot_err[name] = {"mean_deg": float(ang.mean()), "max_deg": float(ang.max())}
    report = {
        "data": str(data_dir), "n_poses": int(len(Ys)), "train": [names[i] for i in train],
        "heldout": [names[i] for i in held], "seed": seed,
        "skeleton": {"agreement": agree.overall, "per_part": agree.per_part, "n_parts": model.n_parts,
                     "mapping": agree.mapping, "rotation_error_vs_gt": rot_err},
        "heldout_error": {k: _stats(np.stack(v), vparts, PARTS) for k, v in errs.items()},
        "train_error": {"scape": _stats(train_err, vparts, PARTS)},
        "seconds": {"learn": t_learn, "lbs_fit": t_lbs, "fit_per_mesh": t_syn / len(held),
                    **{f"learn_{k}": v for k, v in model.settings["seconds"].items()}},
        "solver_backend": model.solver.backend,
        "model": model,
    }
    return report


def format_report(rep: dict) -> str:
    """A plain-text summary of :func:`evaluate_pose_model`'s report."""
    sk = rep["skeleton"]
    lines = [f"skeleton agreement with GT parts: {sk['agreement'] * 100:.1f}% of triangles ({sk['n_parts']} parts)"]
    lines.append("  per part: " + ", ".join(f"{k} {v * 100:.1f}%" for k, v in sk["per_part"].items()))
    re = sk.get("rotation_error_vs_gt", {})
    if re:
        lines.append("  part rotation vs GT (deg, mean/max over all poses): " + ", ".join(
            f"{k} {v['mean_deg']:.1f}/{v['max_deg']:.1f}" for k, v in re.items()))
    lines.append(f"held-out poses ({len(rep['heldout'])}), per-vertex error after the global anchor alignment:")
    lines.append(f"  {'method':<14} {'mean mm':>8} {'p95 mm':>8} {'max mm':>8}")
    for k, v in rep["heldout_error"].items():
        lines.append(f"  {k:<14} {v['mean_mm']:>8.2f} {v['p95_mm']:>8.2f} {v['max_mm']:>8.2f}")
    tr = rep["train_error"]["scape"]
    lines.append(f"  {'scape (train)':<14} {tr['mean_mm']:>8.2f} {tr['p95_mm']:>8.2f} {tr['max_mm']:>8.2f}")
    s = rep["seconds"]
    lines.append(f"learning {s['learn']:.1f} s from {len(rep['train'])} meshes; fit {s['fit_per_mesh'] * 1e3:.0f} ms/mesh; "
                 f"solver {rep['solver_backend']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Learning from the testbed's own registrations, evaluated through the dense correspondence
# ---------------------------------------------------------------------------------------------


def carried_face_parts(template_V: np.ndarray, template_F: np.ndarray, gt_template_V: np.ndarray,
                       gt_F: np.ndarray, gt_face_parts: np.ndarray) -> np.ndarray:
    """(m_t,) GT part of every template face (evaluation only): the part of the GT face on which
    the closest point of the template face's centroid lands (GT template pose)."""
    from scape_sim.evaluate.registration import dense_correspondence

    centroids = np.asarray(template_V, float)[np.asarray(template_F)].mean(axis=1)
    face, _, _ = dense_correspondence(centroids, gt_template_V, gt_F)
    return np.asarray(gt_face_parts)[face]


def evaluate_registered_pose_model(data_dir: str | Path, template_V: np.ndarray, template_F: np.ndarray,
                                   registrations: dict[str, np.ndarray], n_heldout: int = 10, seed: int = 0,
                                   settings: PoseLearningSettings = PoseLearningSettings(),
                                   progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Learn the pose model from registrations and evaluate it against the carried GT.

    ``data_dir``: the subjects folder (GT pose meshes ``pose/*.ply``, ``truth/pose.npz``);
    ``template_V`` (n, 3) m, ``template_F``: the register stage's template (made from the scan of
    pose_000); ``registrations``: pose name (``pose_007``) -> (n, 3) m registered vertices in the
    template's topology, only the ones to learn from (the caller leaves unconverged ones out).
    The split is :func:`heldout_split` on the pose indices (the same as the GT path's); the
    training poses without a registration are left out (``left_out``); pose_000 is always in
    training (its registration, or the template itself when it has none).

    The truth of a template-topology mesh of pose i is ``carry(face, bary, GT_i)`` with
    ``dense_correspondence(template, GT_0)``. Each held-out pose is fitted (:func:`fit_pose`) to
    its *registration*; reported (mm, per-vertex): ``heldout_error`` {scape, rigid} vs the carried
    GT, ``heldout_vs_registration`` {scape, rigid} vs the registration itself, ``registration_error``
    the held-out registrations vs the carried GT, ``template_pose`` pose_000's fit to its
    registration vs its carried GT, ``train_error`` {scape} vs the carried GT. Skeleton agreement
    against the GT parts carried to the template faces (:func:`carried_face_parts`)."""
    from scape_sim.evaluate.registration import carry, dense_correspondence
    from scape_sim.subjects import PARTS, DatasetTruth

    data_dir = Path(data_dir)
    truth = DatasetTruth.load(data_dir / "truth" / "pose.npz")
    _, gtF, GT, names = load_registered_meshes(data_dir / "pose", data_dir / "pose" / "pose_000.ply")
    names = [Path(n).stem for n in names]
    X = np.asarray(template_V, np.float64)
    F = np.asarray(template_F, np.int64)
    train_all, held_all = heldout_split(len(GT), n_heldout, seed)
    have = {n: np.asarray(v, np.float64) for n, v in registrations.items()}
    bad = [n for n, v in have.items() if v.shape != X.shape]
    if bad:
        raise InputError(f"registrations {', '.join(bad)}: not in the template's topology ({len(X)} vertices)")
    Y = {}
    for i in train_all:
        if names[i] in have:
            Y[i] = have[names[i]]
        elif i == 0:
            log.info("pose model from registrations: %s has no registration to learn from; the template "
                     "itself stands for it", names[0])
            Y[i] = X
    train = np.array([i for i in train_all if i in Y])
    left_out = [names[i] for i in train_all if i not in Y]
    held = np.array([i for i in held_all if names[i] in have])
    held_left_out = [names[i] for i in held_all if names[i] not in have]
    for n in left_out + held_left_out:
        log.info("pose model from registrations: %s left out (no converged registration)", n)
    if len(held) == 0:
        raise InputError("pose model from registrations: no held-out pose has a converged registration")
    n_steps = 3 + len(held) + 1

    def step(done: int, what: str) -> None:
        if progress:
            progress(done, n_steps, what)

    face, bary, _ = dense_correspondence(X, GT[0], gtF)
    T = np.stack([carry(face, bary, G, gtF) for G in GT])                  # (N, n, 3) truth per pose
    vparts = np.asarray(truth.face_parts)[face]                             # GT part of each template vertex
    t0 = time.perf_counter()
    model = learn_pose_model(X, F, np.stack([Y[i] for i in train]), settings, where="registered pose meshes",
                             progress=lambda done, _, what: step(done, what))
    t_learn = time.perf_counter() - t0
    tparts = carried_face_parts(X, F, GT[0], gtF, truth.face_parts)
    agree = skeleton_agreement(model.face_parts, tparts)
    model.solver  # factor once
    vs_gt = {"scape": [], "rigid": []}
    vs_reg = {"scape": [], "rigid": []}
    reg_err = []
    t_syn = 0.0
    for k, i in enumerate(held):
        step(3 + k, f"held-out pose {names[i]}")
        R = have[names[i]]
        t1 = time.perf_counter()
        fs = fit_pose(model, R)
        t_syn += time.perf_counter() - t1
        fr = fit_pose(model, R, pose_deformation=False)
        for key, f in (("scape", fs), ("rigid", fr)):
            vs_gt[key].append(np.linalg.norm(f.vertices - T[i], axis=1))
            vs_reg[key].append(f.errors)
        reg_err.append(np.linalg.norm(R - T[i], axis=1))
    step(n_steps, "done")
    f0 = fit_pose(model, Y[0])
    train_err = np.stack([np.linalg.norm(fit_pose(model, Y[i]).vertices - T[i], axis=1) for i in train])
    train_reg_err = np.stack([np.linalg.norm(Y[i] - T[i], axis=1) for i in train])

    def st(e) -> dict:
        return _stats(np.atleast_2d(np.stack(e) if isinstance(e, list) else e), vparts, PARTS)
    return {
        "data": str(data_dir), "meshes": "registered", "n_poses": len(GT),
        "train": [names[i] for i in train], "heldout": [names[i] for i in held], "seed": seed,
        "left_out": left_out, "heldout_left_out": held_left_out,
        "n_learned": len(train), "n_left_out": len(left_out) + len(held_left_out),
        "skeleton": {"agreement": agree.overall, "per_part": agree.per_part, "n_parts": model.n_parts,
                     "mapping": agree.mapping, "vs": "GT parts carried to the template faces"},
        "heldout_error": {k: st(v) for k, v in vs_gt.items()},
        "heldout_vs_registration": {k: st(v) for k, v in vs_reg.items()},
        "registration_error": st(reg_err),
        "template_pose": {"vs_gt": st(np.linalg.norm(f0.vertices - T[0], axis=1)),
                          "vs_registration": st(f0.errors),
                          "registration_vs_gt": st(np.linalg.norm(Y[0] - T[0], axis=1))},
        "train_error": {"scape": st(train_err), "registration": st(train_reg_err)},
        "seconds": {"learn": t_learn, "fit_per_mesh": t_syn / len(held),
                    **{f"learn_{k}": v for k, v in model.settings.get("seconds", {}).items()}},
        "solver_backend": model.solver.backend,
        "model": model,
    }

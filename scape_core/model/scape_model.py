"""The SCAPE model: data (template, skeleton, pose regression, optional shape model) plus synthesis.

``ScapeModel.synthesize(pose, shape=None)`` evaluates the seed's generative model

    v_kj = R_l[k] S_k Q_k(pose) v_hat_kj

and solves the least-squares over triangle edges for the vertices with the one prefactored
:class:`~scape_core.model.deformation.DeformationSolver` (factored on first use, reused by every call).

The shape model is optional (a later stage fills it): ``shape_mean`` (m, 9) and ``shape_basis``
(d, m, 9) -- the PCA of the flattened S matrices, S_k = reshape(mean_k + sum_d beta_d basis_dk).
``shape=None`` means S = I; ``shape`` may also be explicit per-triangle matrices (m, 3, 3) or
PCA coefficients (d,).

File format: one NPZ (:func:`scape_core.io.save_npz`) with ``format = "scape-model"``,
``version = MODEL_VERSION`` and the dataclass fields; :meth:`ScapeModel.load` validates fields,
shapes and ranges and raises InputError naming the file.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.mesh import check_triangles, triangle_areas
from scape_core.settings_groups import check_int, check_number
from scape_core.validate import check_learned, check_output_file
from scape_core.io.adapters import vertex_array
from scape_core.io.files import json_default, load_npz, save_npz
from scape_core.model.deformation import DeformationSolver
from scape_core.model.jacobian import edge_jacobian_pattern, regression_edges
from scape_core.model.pose_model import (
    MIN_POSES,
    estimate_deformations,
    features,
    fit_regression,
    fit_scaled_regression,
    predict_deformations,
    triangle_joints,
)
from scape_core.model.pose_prior import PosePrior, learn_pose_prior
from scape_core.model.skeleton import Skeleton, part_motions, recover_skeleton

log = logging.getLogger(__name__)


MODEL_FORMAT = "scape-model"


MODEL_VERSION = 2
#: Version 1 kept the pose prior, pose candidates and marker map inside the ``settings`` JSON;
#: it is read and converted.
READ_VERSIONS = (1, 2)


@dataclass(frozen=True, eq=False)  # array fields: compare explicitly
class ScapeModel:
    """A learned SCAPE model. Shapes: n vertices, m triangles, L parts, J = L - 1 joints.

    - template_vertices (n, 3) m, faces (m, 3)
    - face_parts (m,), root (int), part_parent (L,), joint_parent (J,), joint_child (J,),
      joint_centres (J, 3) m: the skeleton (:class:`scape_core.model.skeleton.Skeleton`)
    - triangle_joints (m, 2): each triangle's two nearest joints; regression (m, 9, 7): a_k,lm
      on [twist_j1 (rad), twist_j2 (rad), 1]
    - anchor ("mean" or "vertex"), anchor_vertex: global placement of synthesized meshes
    - settings: learning settings and diagnostics (JSON-able dict, informational; its "seconds"
      timings live only in memory, so saved files are byte-deterministic)
    - shape_mean (m, 9) or None, shape_basis (d, m, 9) or None: the optional body-shape PCA
    - pose_prior: the learned prior over the joints' relative rotations
      (:class:`scape_core.model.pose_prior.PosePrior`, learned with the pose model) or None
    - pose_candidates (K, J, 3) rad or None: joint twists of stored poses that seed the
      marker-free pose search (``scape learn-shape --pose-dir``)
    - marker_map: marker name -> template vertex id (the markers completion and animation accept)
    """

    template_vertices: np.ndarray
    faces: np.ndarray
    face_parts: np.ndarray
    root: int
    part_parent: np.ndarray
    joint_parent: np.ndarray
    joint_child: np.ndarray
    joint_centres: np.ndarray
    triangle_joints: np.ndarray
    regression: np.ndarray
    anchor: str = "mean"
    anchor_vertex: int = 0
    settings: dict = field(default_factory=dict)
    shape_mean: np.ndarray | None = None
    shape_basis: np.ndarray | None = None
    pose_prior: PosePrior | None = None
    pose_candidates: np.ndarray | None = None
    marker_map: dict = field(default_factory=dict)

    # -- structure ---------------------------------------------------------------------------

    @property
    def n_vertices(self) -> int:
        return len(self.template_vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def n_parts(self) -> int:
        return len(self.part_parent)

    @property
    def n_joints(self) -> int:
        return len(self.joint_parent)

    @property
    def has_shape_model(self) -> bool:
        return self.shape_basis is not None

    @functools.cached_property
    def skeleton(self) -> Skeleton:
        return Skeleton(self.face_parts, int(self.root), self.part_parent, self.joint_parent, self.joint_child,
                        self.joint_centres)

    @functools.cached_property
    def solver(self) -> DeformationSolver:
        """The prefactored edge solver (built on first use; reused by every synthesis)."""
        return DeformationSolver.build(self.template_vertices, self.faces, anchor=self.anchor,
                                       anchor_vertex=self.anchor_vertex)

    # -- pose --------------------------------------------------------------------------------

    def part_rotations(self, pose: np.ndarray, root_rotation: np.ndarray | None = None) -> np.ndarray:
        """Absolute part rotations (L, 3, 3) from ``pose``: either part rotations (L, 3, 3) (returned
        as float arrays) or joint twists (J, 3) rad (forward kinematics from ``root_rotation``, default I)."""
        pose = np.asarray(pose, np.float64)
        if pose.shape == (self.n_parts, 3, 3):
            return pose
        if pose.shape == (self.n_joints, 3):
            return self.skeleton.rotations_from_twists(pose, root_rotation)
        raise ValueError(f"pose must be part rotations ({self.n_parts}, 3, 3) or joint twists ({self.n_joints}, 3), "
                         f"got {pose.shape}")

    def pose_deformations(self, R: np.ndarray) -> np.ndarray:
        """Predicted Q (m, 3, 3) for part rotations R (L, 3, 3)."""
        return predict_deformations(self.regression, self.skeleton.joint_twists(R), self.triangle_joints)

    def shape_deformations(self, shape: Any) -> np.ndarray | None:
        """S (m, 3, 3) from ``shape``: None -> None (identity), (m, 3, 3) matrices, or (d,) PCA coefficients."""
        if shape is None:
            return None
        s = np.asarray(shape, np.float64)
        if s.shape == (self.n_faces, 3, 3):
            return s
        if s.ndim == 1:
            if self.shape_basis is None or self.shape_mean is None:
                raise ValueError("this model has no shape model: pass shape=None or S matrices (m, 3, 3)")
            if len(s) != len(self.shape_basis):
                raise ValueError(f"shape coefficients must be ({len(self.shape_basis)},), got {s.shape}")
            return (self.shape_mean + np.einsum("d,dkp->kp", s, self.shape_basis)).reshape(-1, 3, 3)
        raise ValueError(f"shape must be None, S matrices ({self.n_faces}, 3, 3) or PCA coefficients (d,), got {s.shape}")

    def triangle_transforms(self, pose: np.ndarray, shape: Any = None, *, pose_deformation: bool = True,
                            root_rotation: np.ndarray | None = None) -> np.ndarray:
        """Per-triangle transforms R_l[k] S_k Q_k (m, 3, 3). ``pose_deformation=False`` uses Q = I
        (the rigid-parts baseline)."""
        R = self.part_rotations(pose, root_rotation)
        T = R[self.face_parts]
        S = self.shape_deformations(shape)
        if pose_deformation:
            Q = self.pose_deformations(R)
            M = Q if S is None else S @ Q
        else:
            M = S
        return T if M is None else T @ M

    @functools.cached_property
    def regression_edges(self) -> np.ndarray:
        """(m, 2, 6, 3): the pose regression's derivative on the template edges
        (:func:`scape_core.model.jacobian.regression_edges`), computed on first use."""
        return regression_edges(self)

    @functools.cached_property
    def edge_jacobian_pattern(self) -> dict:
        """The sparsity of d edges / d part rotations
        (:func:`scape_core.model.jacobian.edge_jacobian_pattern`), computed on first use."""
        return edge_jacobian_pattern(self)

    @functools.cached_property
    def _by_part(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Triangles sorted by part: (order (m,), bounds (L+1,), edge regression (m, 2, 3, 7) and
        triangle joints (m, 2) in that order). The edge regression is the regression applied to
        the template edges, so that Q_k v_hat_kj = edge_regression_kj . features_k."""
        order = np.argsort(self.face_parts, kind="stable")
        bounds = np.searchsorted(self.face_parts[order], np.arange(self.n_parts + 1))
        A = self.regression.reshape(-1, 3, 3, self.regression.shape[-1])[order]
        B = np.einsum("krcf,kjc->kjrf", A, self.solver.edges_hat[order])
        return order, bounds, np.ascontiguousarray(B), self.triangle_joints[order]

    def edges(self, pose: np.ndarray, shape: Any = None, *, pose_deformation: bool = True,
              root_rotation: np.ndarray | None = None) -> np.ndarray:
        """The model's edge vectors R_l[k] S_k Q_k v_hat_kj (m, 2, 3) m for ``pose`` (see :meth:`synthesize`).

        This is what the deformation solver integrates (completion adds point constraints to it)."""

        R = self.part_rotations(pose, root_rotation)
        order, bounds, B, tj = self._by_part
        if pose_deformation:
            f = features(self.skeleton.joint_twists(R), tj)                 # (m, 7), part-sorted
            E = np.einsum("kjrf,kf->kjr", B, f)                             # Q v_hat (m, 2, 3)
        else:
            E = self.solver.edges_hat[order]
        S = self.shape_deformations(shape)
        if S is not None:
            E = np.einsum("krc,kjc->kjr", S[order], E)
        for l in range(self.n_parts):  # one small BLAS product per part (L ~ 16), on contiguous slices
            E[bounds[l]:bounds[l + 1]] = E[bounds[l]:bounds[l + 1]] @ R[l].T
        out = np.empty_like(E)
        out[order] = E
        return out

    def synthesize(self, pose: np.ndarray, shape: Any = None, *, translation: np.ndarray | None = None,
                   pose_deformation: bool = True, root_rotation: np.ndarray | None = None) -> np.ndarray:
        """Vertices (n, 3) m of the model in ``pose`` (part rotations (L, 3, 3) or joint twists (J, 3)).

        ``shape``: see :meth:`shape_deformations`. ``translation`` (3,): where the anchor goes
        (the vertex mean for anchor "mean"; default the template's). ``pose_deformation=False``
        gives the rigid-parts mesh (Q = I)."""
        E = self.edges(pose, shape, pose_deformation=pose_deformation, root_rotation=root_rotation)
        return self.solver.solve(E, anchor_position=translation)

    # -- I/O ---------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> None:
        """Write the model as one NPZ (see the module docstring), once :meth:`validate` passes
        (a model with NaN coefficients is never written); InputError naming the file when the
        path is a folder or its folder cannot be written, or the model is invalid."""
        path = check_output_file(path, flag="model file")
        self.validate(str(path), problem="not written, the model is invalid")
        arrays: dict[str, Any] = {
            "format": np.array(MODEL_FORMAT), "version": np.array(MODEL_VERSION),
            # timings are not saved: the same data and settings give the same bytes
            "settings": np.array(json.dumps({k: v for k, v in self.settings.items() if k != "seconds"},
                                            sort_keys=True, default=json_default)),
            "anchor": np.array(self.anchor), "anchor_vertex": np.array(self.anchor_vertex, np.int64),
            "root": np.array(self.root, np.int64),
            "marker_map": np.array(json.dumps(self.marker_map, sort_keys=True)),
        }
        if self.pose_prior is not None:
            arrays["pose_prior"] = np.array(json.dumps(self.pose_prior.to_dict(), sort_keys=True))
        if self.pose_candidates is not None:
            arrays["pose_candidates"] = np.asarray(self.pose_candidates, np.float64)
        for f in ("template_vertices", "faces", "face_parts", "part_parent", "joint_parent", "joint_child",
                  "joint_centres", "triangle_joints", "regression", "shape_mean", "shape_basis"):
            v = getattr(self, f)
            if v is not None:
                arrays[f] = np.asarray(v)
        save_npz(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike | bytes, name: str | None = None) -> "ScapeModel":
        """Read and validate a model file; InputError naming the file on any problem.

        ``path`` may also be the model file's content (bytes, or a binary file object), as a
        sweep sends it to the machines of a dask cluster; errors then name it ``name`` (default
        ``<model bytes>``)."""
        req = ("format", "version", "template_vertices", "faces", "face_parts", "root", "part_parent",
               "joint_parent", "joint_child", "joint_centres", "triangle_joints", "regression")
        if isinstance(path, (bytes, bytearray, memoryview)) or hasattr(path, "read"):
            label = name or "<model bytes>"
            d = load_npz(path, required=req, name=label)
            path = label  # only named in messages from here on
        else:
            path = Path(path)
            d = load_npz(path, required=req)
        try:
            fmt = str(d["format"])
            ver = int(d["version"])
        except Exception:
            raise InputError(f"{path}: unreadable format/version fields") from None
        if fmt != MODEL_FORMAT:
            raise InputError(f"{path}: not a SCAPE model (format {fmt!r}, expected {MODEL_FORMAT!r})")
        if ver not in READ_VERSIONS:
            raise InputError(f"{path}: model version {ver} is not supported (this code reads versions "
                             f"{', '.join(map(str, READ_VERSIONS))})")
        settings = _json_field(d, "settings", path, {})
        if not isinstance(settings, dict):
            raise InputError(f"{path}: field settings must be a JSON object, got {type(settings).__name__}")
        # version 1 kept the learned extras in its settings
        prior = _json_field(d, "pose_prior", path, settings.pop("pose_prior", None))
        mm = _json_field(d, "marker_map", path, settings.pop("marker_map", None) or {})
        pc = d["pose_candidates"] if "pose_candidates" in d else settings.pop("pose_candidates", None)
        if not isinstance(mm, dict):
            raise InputError(f"{path}: field marker_map must be a JSON object (name -> template vertex id)")
        try:
            pc = None if pc is None else np.asarray(pc, np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{path}: field pose_candidates must be an array (K, J, 3) of joint twists") from None
        def arr(name: str, dtype: type, ndim: int) -> np.ndarray:
            a = d[name]
            if a.ndim != ndim or a.dtype.kind not in ("iu" if dtype is np.int64 else "iuf"):
                raise InputError(f"{path}: field {name} must be a {ndim}-d {'integer' if dtype is np.int64 else 'number'} "
                                 f"array, got {a.ndim}-d {a.dtype}")
            return a.astype(dtype)

        def integer(name: str, default: int) -> int:
            if name not in d:
                return default
            a = d[name]
            if a.shape != () or a.dtype.kind not in "iu":
                raise InputError(f"{path}: field {name} must be one integer, got a {a.dtype} array of shape {a.shape}")
            return int(a)

        n_parts = len(arr("part_parent", np.int64, 1))
        m = cls(
            template_vertices=arr("template_vertices", np.float64, 2), faces=arr("faces", np.int64, 2),
            face_parts=arr("face_parts", np.int64, 1), root=integer("root", 0),
            part_parent=arr("part_parent", np.int64, 1), joint_parent=arr("joint_parent", np.int64, 1),
            joint_child=arr("joint_child", np.int64, 1), joint_centres=arr("joint_centres", np.float64, 2),
            triangle_joints=arr("triangle_joints", np.int64, 2), regression=arr("regression", np.float64, 3),
            anchor=str(d["anchor"]) if "anchor" in d else "mean",
            anchor_vertex=integer("anchor_vertex", 0), settings=settings,
            shape_mean=arr("shape_mean", np.float64, 2) if "shape_mean" in d else None,
            shape_basis=arr("shape_basis", np.float64, 3) if "shape_basis" in d else None,
            pose_prior=None if prior is None else PosePrior.from_dict(prior, n_parts, f"{path}: field pose_prior"),
            pose_candidates=pc, marker_map=mm,
        )
        m.validate(str(path))
        return m

    def validate(self, where: str = "model", problem: str = "corrupt model") -> None:
        """Check shapes, index ranges and finiteness; InputError naming ``where`` (and ``problem``,
        what an invalid model means there)."""
        n, m, L = self.n_vertices, self.n_faces, self.n_parts
        J = self.n_joints

        def bad(msg: str) -> InputError:
            return InputError(f"{where}: {problem}: {msg}")

        if self.template_vertices.ndim != 2 or self.template_vertices.shape[1] != 3:
            raise bad(f"template_vertices shape {self.template_vertices.shape}, expected (n, 3)")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise bad(f"faces shape {self.faces.shape}, expected (m, 3)")
        for name, arr, shape in (("face_parts", self.face_parts, (m,)), ("joint_parent", self.joint_parent, (L - 1,)),
                                 ("joint_child", self.joint_child, (L - 1,)), ("joint_centres", self.joint_centres, (J, 3)),
                                 ("triangle_joints", self.triangle_joints, (m, 2)),
                                 ("regression", self.regression, (m, 9, 7))):
            if arr.shape != shape:
                raise bad(f"{name} shape {arr.shape}, expected {shape}")
        if self.faces.min() < 0 or self.faces.max() >= n:
            raise bad("face indices out of range")
        if self.face_parts.min() < 0 or self.face_parts.max() >= L or not (0 <= self.root < L):
            raise bad("part ids out of range")
        for name, arr in (("joint_parent", self.joint_parent), ("joint_child", self.joint_child)):
            if len(arr) and (arr.min() < 0 or arr.max() >= L):
                raise bad(f"{name} out of range")
        if len(self.triangle_joints) and J and (self.triangle_joints.min() < 0 or self.triangle_joints.max() >= J):
            raise bad("triangle_joints out of range")
        for name in ("template_vertices", "joint_centres", "regression"):
            a = np.asarray(getattr(self, name))
            if not np.isfinite(a).all():
                raise bad(f"{name} has {int((~np.isfinite(a)).sum())} of {a.size} values NaN or infinite")
        if self.anchor not in ("mean", "vertex") or not (0 <= self.anchor_vertex < n):
            raise bad(f"anchor {self.anchor!r} / anchor_vertex {self.anchor_vertex}")
        if (self.shape_mean is None) != (self.shape_basis is None):
            raise bad("shape_mean and shape_basis must both be present or both absent")
        if self.shape_mean is not None:
            if self.shape_mean.shape != (m, 9) or self.shape_basis.ndim != 3 or self.shape_basis.shape[1:] != (m, 9):
                raise bad(f"shape model shapes {self.shape_mean.shape}, {self.shape_basis.shape}")
            for name in ("shape_mean", "shape_basis"):
                a = np.asarray(getattr(self, name))
                if not np.isfinite(a).all():
                    raise bad(f"{name} has {int((~np.isfinite(a)).sum())} of {a.size} values NaN or infinite")
        if self.pose_prior is not None:
            for name in ("mean_twist", "precision"):
                a = np.asarray(getattr(self.pose_prior, name), np.float64)
                if not np.isfinite(a).all():
                    raise bad(f"pose_prior.{name} has {int((~np.isfinite(a)).sum())} of {a.size} values NaN or infinite")
        if self.pose_candidates is not None and (self.pose_candidates.ndim != 3 or self.pose_candidates.shape[1:] != (J, 3)
                                                 or not np.isfinite(self.pose_candidates).all()):
            raise bad(f"pose_candidates shape {self.pose_candidates.shape}, expected (K, {J}, 3), finite")
        for k, v in self.marker_map.items():
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (0 <= int(v) < n):
                raise bad(f"marker_map: marker {k!r} -> {v!r} is not a vertex id in [0, {n})")
        check_triangles(self.template_vertices, self.faces, where)

    def with_shape_model(self, shape_mean: np.ndarray, shape_basis: np.ndarray) -> "ScapeModel":
        """A copy with a body-shape PCA attached (mean (m, 9), basis (d, m, 9))."""
        return replace(self, shape_mean=np.asarray(shape_mean, np.float64), shape_basis=np.asarray(shape_basis, np.float64))


def _json_field(d: dict, name: str, path: Path | str, default: Any) -> Any:
    """The JSON text stored in NPZ field ``name``, parsed (``default`` when absent)."""
    if name not in d:
        return default
    try:
        return json.loads(str(d[name]))
    except json.JSONDecodeError:
        raise InputError(f"{path}: field {name} is not valid JSON") from None


@dataclass(frozen=True)
class PoseLearningSettings:
    """Settings of :func:`learn_pose_model` (see :mod:`scape_core.model.skeleton` and :mod:`scape_core.model.pose_model`).

    n_parts: rigid parts (16); n_patches, potts, em_iterations, joint_ridge (rad^2), seed: skeleton;
    smoothness (w_s / h^2), identity_weight (eps / h^2): Q estimation; ridge (rad^2): regression;
    instance_scale: fit one isotropic scale per mesh beside the regression (default True; False is
    the plain regression, where each mesh's own size leaks into the model:
    :func:`~scape_core.model.pose_model.fit_scaled_regression`); prior_min_sd_deg: the floor on
    every direction's SD in the learned pose prior (:mod:`scape_core.model.pose_prior`, the
    model's ``pose_prior``).
    """

    n_parts: int = 16
    n_patches: int = 400
    potts: float = 0.5
    em_iterations: int = 6
    joint_ridge: float = 0.01
    seed: int = 0
    smoothness: float = 0.1
    identity_weight: float = 1e-4
    ridge: float = 1e-4
    instance_scale: bool = True
    prior_min_sd_deg: float = 3.0

    def __post_init__(self) -> None:
        """InputError naming the field (and its ``scape learn-pose`` flag) unless every value is a
        finite number in its range: n_parts >= 2 (the regression needs a joint), n_patches >= 1,
        em_iterations >= 0, seed >= 0 (integers); potts, smoothness, ridge >= 0; joint_ridge and
        identity_weight > 0 (they keep the joint and Q solves positive definite);
        0 < prior_min_sd_deg <= 180; instance_scale a bool."""
        flags = {"n_parts": "--parts", "seed": "--seed", "smoothness": "--smoothness", "ridge": "--ridge"}

        def w(name: str) -> str:
            return f"PoseLearningSettings.{name}" + (f" ({flags[name]})" if name in flags else "")

        check_int(w("n_parts"), self.n_parts, 2)
        check_int(w("n_patches"), self.n_patches, 1)
        check_number(w("potts"), self.potts, 0.0)
        check_int(w("em_iterations"), self.em_iterations, 0)
        check_number(w("joint_ridge"), self.joint_ridge, 0.0, low_open=True)
        check_int(w("seed"), self.seed, 0)
        check_number(w("smoothness"), self.smoothness, 0.0)
        check_number(w("identity_weight"), self.identity_weight, 0.0, low_open=True)
        check_number(w("ridge"), self.ridge, 0.0)
        if not isinstance(self.instance_scale, bool):
            raise InputError(f"{w('instance_scale')} must be true or false, got {self.instance_scale!r}")
        check_number(w("prior_min_sd_deg"), self.prior_min_sd_deg, 0.0, low_open=True, high=180.0)


def learn_pose_model(X: np.ndarray, F: np.ndarray, Ys: np.ndarray,
                     settings: PoseLearningSettings = PoseLearningSettings(),
                     where: str = "pose data set",
                     progress: Callable[[int, int, str], None] | None = None) -> ScapeModel:
    """Learn skeleton, Q and the regression from registered meshes in correspondence.

    X (n, 3) m template; F (m, 3); Ys (N, n, 3) m instances (the template itself may be one of
    them, and should be: it anchors Q = I at the template pose). Raises InputError (naming
    ``where``) with fewer than MIN_POSES instances, degenerate template triangles, meshes that
    do not move (:func:`~scape_core.model.skeleton.recover_skeleton`) or a learned array that is
    not finite. Joints that barely move and tiny parts are logged as warnings and listed in
    ``settings["skeleton"]["warnings"]``. ``progress``: optional ``progress(done, total, what)``
    over the 3 steps (the skeleton, the pose deformations Q, the regression and the pose prior),
    done = 0, 1, 2, 3, ``what`` naming the step then running ("done" at the end).
    """
    t0 = time.perf_counter()
    if not isinstance(settings, PoseLearningSettings):
        raise InputError(f"{where}: settings must be PoseLearningSettings, got {type(settings).__name__}")
    X = np.asarray(X, np.float64)
    F = np.asarray(F, np.int64)
    Ys = np.asarray(Ys, np.float64)
    check_triangles(X, F, where + " (template)")
    if Ys.ndim != 3 or Ys.shape[1:] != X.shape:
        raise InputError(f"{where}: meshes must be (N, {len(X)}, 3) like the template, got {Ys.shape}")
    if not np.isfinite(Ys).all():
        raise InputError(f"{where}: {int((~np.isfinite(Ys).all(axis=2)).sum())} mesh vertices are NaN or infinite")
    if len(Ys) < MIN_POSES:
        raise InputError(f"{where}: {len(Ys)} poses, the pose regression needs at least {MIN_POSES}")
    s = settings
    steps = ("skeleton", f"pose deformations Q of {len(Ys)} meshes", "regression and pose prior", "done")
    if progress:
        progress(0, 3, steps[0])
    skel, sdiag = recover_skeleton(X, Ys, F, s.n_parts, n_patches=s.n_patches, potts=s.potts,
                                   em_iterations=s.em_iterations, joint_ridge=s.joint_ridge, seed=s.seed,
                                   where=where)
    check_learned(where, "joint centres", skel.joint_centres,
                   f"joint_ridge={s.joint_ridge:g} too small for joints that barely move, or extreme coordinates")
    t1 = time.perf_counter()
    if progress:
        progress(1, 3, steps[1])
    R, _ = part_motions(X, Ys, F, skel.face_parts, skel.n_parts)
    Q = estimate_deformations(X, F, Ys, skel.face_parts, R, smoothness=s.smoothness,
                              identity_weight=s.identity_weight)
    check_learned(where, "pose deformations Q", Q,
                   f"smoothness={s.smoothness:g} / identity_weight={s.identity_weight:g} make the Q solve "
                   f"singular or overflow, or extreme coordinates")
    t2 = time.perf_counter()
    if progress:
        progress(2, 3, steps[2])
    tj = triangle_joints(skel, X, F)
    if s.instance_scale:
        A, scales = fit_scaled_regression(Q, skel.joint_twists(R), tj, s.ridge, areas=triangle_areas(X, F))
    else:
        A, scales = fit_regression(Q, skel.joint_twists(R), tj, s.ridge), np.ones(len(Ys))
    check_learned(where, "regression coefficients", A,
                   f"ridge={s.ridge:g} leaves the twist regression singular or overflows")
    prior = learn_pose_prior(R, skel.part_parent, s.prior_min_sd_deg)
    check_learned(where, "pose prior", np.concatenate([prior.mean_twist.ravel(), prior.precision.ravel()]),
                   f"prior_min_sd_deg={s.prior_min_sd_deg:g}")
    t3 = time.perf_counter()
    if progress:
        progress(3, 3, steps[3])
    info = {
        "learning": {k: getattr(s, k) for k in s.__dataclass_fields__},
        "n_instances": int(len(Ys)),
        "instance_scale": {"sd_percent": round(float(np.std(scales) * 100), 4),
                           "scales": [round(float(v), 6) for v in scales]},
        "skeleton": {"part_sizes": list(sdiag.part_sizes), "potts_lambda_m2": sdiag.potts_lambda,
                     "em_iterations": sdiag.em_iterations,
                     "largest_patch_rotation_deg": round(sdiag.largest_patch_rotation_deg, 3),
                     "joint_max_rotation_deg": [round(a, 3) for a in sdiag.joint_max_rotation_deg],
                     "warnings": list(sdiag.warnings)},
        "seconds": {"skeleton": t1 - t0, "deformations": t2 - t1, "regression": t3 - t2, "total": t3 - t0},
    }
    log.info("pose model learned from %d meshes in %.1f s (skeleton %.1f, Q %.1f, regression %.1f)",
             len(Ys), t3 - t0, t1 - t0, t2 - t1, t3 - t2)
    return ScapeModel(
        template_vertices=X, faces=F, face_parts=skel.face_parts, root=skel.root, part_parent=skel.part_parent,
        joint_parent=skel.joint_parent, joint_child=skel.joint_child, joint_centres=skel.joint_centres,
        triangle_joints=tj, regression=A, settings=info, pose_prior=prior,
    )



@dataclass(frozen=True, eq=False)  # array fields: compare explicitly
class PoseFit:
    """A fit of the model's pose to a mesh in the template's topology.

    part_rotations (L, 3, 3); joint_twists (J, 3) rad; vertices (n, 3) m the reconstruction after
    the global anchor alignment; errors (n,) m per-vertex distance to the target."""

    part_rotations: np.ndarray
    joint_twists: np.ndarray
    vertices: np.ndarray
    errors: np.ndarray

    @property
    def mean_error(self) -> float:
        return float(self.errors.mean())


def fit_pose(model: ScapeModel, Y: np.ndarray, *, pose_deformation: bool = True, shape: Any = None,
             where: str = "mesh") -> PoseFit:
    """Fit the model's pose to ``Y`` (n, 3) m (same topology as the template; or a mesh object,
    :func:`~scape_core.io.adapters.vertex_array`): part rotations by
    Procrustes on each part's vertices, synthesis, then the translation that best aligns the
    result (the anchor "mean" placed on Y's mean; for anchor "vertex", on Y's anchor vertex)."""
    Y = vertex_array(Y, where)
    if Y.shape != model.template_vertices.shape:
        raise InputError(f"{where}: {len(Y)} vertices, the model's template has {model.n_vertices}")
    R, _ = part_motions(model.template_vertices, Y, model.faces, model.face_parts, model.n_parts)
    target = Y.mean(axis=0) if model.anchor == "mean" else Y[model.anchor_vertex]
    V = model.synthesize(R, shape, translation=target, pose_deformation=pose_deformation)
    err = np.linalg.norm(V - Y, axis=1)
    return PoseFit(R, model.skeleton.joint_twists(R), V, err)

"""Ground-truth people from the ``anny`` body model (MakeHuman-based, CC0 assets in the wheel).

Two data sets, as in the SCAPE paper:

- the **pose data set**: one person in ``n_poses`` poses (the template pose first),
- the **body data set**: ``n_bodies`` adults of both sexes, each in a small random
  perturbation of the scanning stance.

Meshes are the main body of anny (eyes, teeth and tongue removed: 13,348 vertices,
26,692 triangles, watertight), posed by dual-quaternion skinning plus the pose-dependent
soft-tissue model of :mod:`scape_sim.tissue`, placed in the world convention (metres,
z up, standing on the floor z = 0, pelvis over the origin, facing -y).

What only the simulation knows (16-part segmentation, joint centres, part rotations,
landmark vertices, phenotype and pose parameters) is kept in a :class:`DatasetTruth`,
saved apart from the meshes, and read only by evaluation.

Anny builds a cache on first use (about a minute or three); it lives in ``ANNY_CACHE_DIR``
(default ``~/.cache/anny``) and is reused by every later run.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import load_npz, save_npz, write_json
from scape_core.io.mesh import save_ply
from scape_sim import poses as P
from scape_sim.parts import PARTS, segment_faces, vertex_parts
from scape_sim.tissue import TissueRig, build_tissue_rig, tissue_offsets

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# Body-model constants
# ---------------------------------------------------------------------------------------------

ANNY_TOPOLOGY = "anny-noeyes-notongue"

#: The bone whose rigid motion is the part's ground-truth rotation.
PART_REP_BONE: dict[str, str] = {
    "head": "head", "chest": "spine01", "abdomen": "spine03", "pelvis": "root",
    "upperarm_l": "upperarm01.L", "forearm_l": "lowerarm01.L", "hand_l": "wrist.L",
    "upperarm_r": "upperarm01.R", "forearm_r": "lowerarm01.R", "hand_r": "wrist.R",
    "thigh_l": "upperleg01.L", "shin_l": "lowerleg01.L", "foot_l": "foot.L",
    "thigh_r": "upperleg01.R", "shin_r": "lowerleg01.R", "foot_r": "foot.R",
}
#: Joint centres (truth): the head of the bone below each articulation.
JOINT_CENTRE_BONES: dict[str, str] = {
    "neck": "neck01", "spine_upper": "spine02", "spine_lower": "spine04", "pelvis": "root",
    "shoulder_l": "upperarm01.L", "elbow_l": "lowerarm01.L", "wrist_l": "wrist.L",
    "shoulder_r": "upperarm01.R", "elbow_r": "lowerarm01.R", "wrist_r": "wrist.R",
    "hip_l": "upperleg01.L", "knee_l": "lowerleg01.L", "ankle_l": "foot.L",
    "hip_r": "upperleg01.R", "knee_r": "lowerleg01.R", "ankle_r": "foot.R",
}
#: Segment ends used as bone "tails" (the tissue model's limb axes).
_SEGMENT_END = {"upperarm01": "lowerarm01", "lowerarm01": "wrist", "upperleg01": "lowerleg01",
                "lowerleg01": "foot", "spine04": "spine02", "shoulder01": "upperarm01"}

#: Named landmarks: (bone whose head is the centre, direction, allowed parts). The landmark
#: is the surface vertex furthest along the direction from the centre, close to that ray.
_LANDMARKS: dict[str, tuple[str, tuple[float, float, float], tuple[str, ...]]] = {
    "top_of_head": ("head", (0, 0, 1), ("head",)),
    "sternum": ("spine01", (0, -1, 0), ("chest",)),
    "navel": ("spine04", (0, -1, 0), ("abdomen", "pelvis")),
    "c7": ("neck01", (0, 1, 0.3), ("head", "chest")),
}
for _s, _sx in (("l", 1.0), ("r", -1.0)):
    _S = _s.upper()
    _LANDMARKS.update({
        f"shoulder_{_s}": (f"upperarm01.{_S}", (0.3 * _sx, 0, 1), (f"upperarm_{_s}", "chest")),
        f"elbow_{_s}": (f"lowerarm01.{_S}", (0, 1, 0), (f"upperarm_{_s}", f"forearm_{_s}")),
        f"wrist_{_s}": (f"wrist.{_S}", (_sx, 0, 0), (f"forearm_{_s}", f"hand_{_s}")),
        f"hip_{_s}": (f"upperleg01.{_S}", (_sx, 0, 0), (f"thigh_{_s}", "pelvis")),
        f"knee_{_s}": (f"lowerleg01.{_S}", (0, -1, 0), (f"thigh_{_s}", f"shin_{_s}")),
        f"ankle_{_s}": (f"foot.{_S}", (_sx, 0, 0), (f"shin_{_s}", f"foot_{_s}")),
        f"toe_{_s}": (f"toe2-1.{_S}", (0, -1, 0.2), (f"foot_{_s}",)),
        f"heel_{_s}": (f"foot.{_S}", (0, 1, -0.6), (f"foot_{_s}",)),
    })
LANDMARK_NAMES: tuple[str, ...] = tuple(_LANDMARKS)

PHENOTYPE_NAMES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
#: anny's phenotype range (no extrapolation). gender: 0 male .. 1 female; age: 0 baby, 1/3 child,
#: 2/3 young adult (~25 y), 1 old (~90 y).
PHENOTYPE_RANGE = (0.0, 1.0)
#: The pose data set's person (a male adult).
POSE_SUBJECT = {"gender": 0.0, "age": 0.72, "muscle": 0.6, "weight": 0.5, "height": 0.38, "proportions": 0.5}
#: Sampling ranges of the body data set (adults of both sexes).
BODY_RANGES = {"age": (0.62, 0.92), "muscle": (0.2, 0.85), "weight": (0.15, 0.85),
               "height": (0.25, 0.55), "proportions": (0.2, 0.8)}


@dataclass(frozen=True)
class Phenotype:
    """anny phenotype (each in [0, 1]) and local shape changes (label -> value in [-1, 1])."""

    gender: float = 0.5
    age: float = 0.72
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5
    local_changes: dict[str, float] = field(default_factory=dict)

    def values(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in PHENOTYPE_NAMES], dtype=np.float64)


def validate_phenotype(ph: Phenotype, local_labels: list[str] | None = None, where: str = "phenotype") -> Phenotype:
    """Raise InputError naming the field and the allowed range for out-of-range values."""
    lo, hi = PHENOTYPE_RANGE
    for k in PHENOTYPE_NAMES:
        v = getattr(ph, k)
        if not (np.isfinite(v) and lo <= v <= hi):
            raise InputError(f"{where}: {k}={v!r} is outside its range [{lo}, {hi}]")
    for k, v in ph.local_changes.items():
        if local_labels is not None and k not in local_labels:
            raise InputError(f"{where}: unknown local change {k!r}; allowed: anny's {len(local_labels)} local "
                             f"change labels, e.g. {', '.join(local_labels[:4])}")
        if not (np.isfinite(v) and -1.0 <= v <= 1.0):
            raise InputError(f"{where}: local change {k}={v!r} is outside its range [-1, 1]")
    return ph


# ---------------------------------------------------------------------------------------------
# The body model: anny rest shapes, forward kinematics, DQS + tissue
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RestShape:
    """One person's rest (A-pose) shape. vertices/normals (n, 3) m; bone heads/tails (J, 3)."""

    phenotype: Phenotype
    vertices: np.ndarray
    normals: np.ndarray
    bone_heads: np.ndarray
    bone_tails: np.ndarray
    tissue: TissueRig


@dataclass(frozen=True)
class PosedInstance:
    """A posed GT mesh and its truth. vertices (n, 3) m in the world convention."""

    vertices: np.ndarray
    bone_transforms: np.ndarray   # (J, 4, 4) rest -> posed world, including the placement
    part_rotations: np.ndarray    # (16, 3, 3) rotation of each part from the anny rest pose
    joint_centres: np.ndarray     # (len(JOINT_CENTRE_BONES), 3) m
    translation: np.ndarray       # (3,) placement translation applied after skinning


class BodyModel:
    """anny's body, posed with DQS and the soft-tissue model. Build once, use for many people."""

    def __init__(self) -> None:
        import torch  # heavy imports kept local: the CLI starts fast
        import anny
        from anny.skinning import skinning as anny_skinning

        t0 = time.time()
        self._torch = torch
        self._dqs = anny_skinning.dual_quaternion_skinning
        model = anny.Anny(topology=ANNY_TOPOLOGY, local_changes="default", skinning_method="dqs")
        self._model = model.to(torch.float64)
        self.faces: np.ndarray = self._model.faces.cpu().numpy().astype(np.int64)
        self.bone_labels: list[str] = list(self._model.bone_labels)
        self.bone_parents: list[int] = [int(p) for p in self._model.bone_parents]
        self.local_change_labels: list[str] = list(self._model.local_change_labels)
        self._bone_index = {b: i for i, b in enumerate(self.bone_labels)}
        w = self._model.vertex_bone_weights.cpu().numpy()
        idx = self._model.vertex_bone_indices.cpu().numpy()
        n = w.shape[0]
        dense = np.zeros((n, len(self.bone_labels)))
        np.add.at(dense, (np.repeat(np.arange(n), w.shape[1]), idx.ravel()), w.ravel())
        self.bone_weights_dense = dense
        self.n_vertices = n
        self._joint_bones = [self._bone_index[j.bone] for j in P.JOINTS]
        self._children: list[list[int]] = [[] for _ in self.bone_labels]
        for c, p in enumerate(self.bone_parents):
            if p >= 0:
                self._children[p].append(c)
        self._order = self._topological_order()
        log.info("anny body model ready in %.1f s (%d vertices, %d triangles)", time.time() - t0, n, len(self.faces))

    def _topological_order(self) -> list[int]:
        order, stack = [], [i for i, p in enumerate(self.bone_parents) if p < 0]
        while stack:
            b = stack.pop(0)
            order.append(b)
            stack.extend(self._children[b])
        return order

    def bone(self, name: str) -> int:
        if name not in self._bone_index:
            raise InputError(f"unknown bone {name!r}; allowed: {', '.join(self.bone_labels)}")
        return self._bone_index[name]

    def rest_shape(self, phenotype: Phenotype) -> RestShape:
        """The rest shape of a person (validated phenotype)."""
        import trimesh

        torch = self._torch
        validate_phenotype(phenotype, self.local_change_labels)
        ph = torch.tensor(phenotype.values()[None], dtype=torch.float64)
        lc = torch.zeros((1, len(self.local_change_labels)), dtype=torch.float64)
        for k, v in phenotype.local_changes.items():
            lc[0, self.local_change_labels.index(k)] = float(v)
        fa = torch.zeros((1, 0), dtype=torch.float64)
        with torch.no_grad():
            coeffs = self._model._get_phenotype_blendshape_coefficients(ph, lc, fa)
            rest = self._model.get_rest_model(coeffs)
        V = rest["rest_vertices"][0].cpu().numpy().astype(np.float64)
        heads = rest["rest_bone_heads"][0].cpu().numpy().astype(np.float64)
        tails = heads.copy()
        for i, b in enumerate(self.bone_labels):
            base, _, side = b.partition(".")
            end = _SEGMENT_END.get(base)
            if end is not None:
                tails[i] = heads[self._bone_index[end + (f".{side}" if side and not end.startswith("spine") else "")]]
            elif self._children[i]:
                tails[i] = heads[self._children[i][0]]
            else:
                tails[i] = heads[i] + (heads[i] - heads[max(self.bone_parents[i], 0)]) * 0.5
        normals = np.asarray(trimesh.Trimesh(V, self.faces, process=False).vertex_normals, dtype=np.float64)
        rig = build_tissue_rig(V, normals, self.bone_weights_dense, heads, tails, self.bone_labels)
        return RestShape(phenotype, V, normals, heads, tails, rig)

    def bone_transforms(self, rest: RestShape, pose: P.Pose) -> np.ndarray:
        """(J, 4, 4) rigid rest->posed transforms: each posed joint rotates its subtree about
        its rest head, in rest-pose world axes, composed down the chain."""
        J = len(self.bone_labels)
        local = np.tile(np.eye(4), (J, 1, 1))
        for joint, b in zip(P.JOINTS, self._joint_bones):
            if joint.name in pose:
                R = P.joint_rotation(joint, pose[joint.name])
                h = rest.bone_heads[b]
                local[b, :3, :3] = R
                local[b, :3, 3] = h - R @ h
        T = np.empty_like(local)
        for b in self._order:
            p = self.bone_parents[b]
            T[b] = local[b] if p < 0 else T[p] @ local[b]
        return T

    def pose(self, rest: RestShape, pose: P.Pose, tissue: float = 1.0, heading_deg: float = 0.0,
             offset: tuple[float, float] = (0.0, 0.0)) -> PosedInstance:
        """Pose a person: tissue offsets in the rest pose, DQS, then floor/centre placement.

        ``heading_deg`` turns the placed body about the vertical axis through the origin and
        ``offset`` (x, y, m) then moves it over the floor (motion sequences use both).
        """
        torch = self._torch
        pose = P.validate_pose(pose)
        if not (np.isfinite(tissue) and tissue >= 0):
            raise InputError(f"tissue amplitude must be >= 0, got {tissue!r}")
        T = self.bone_transforms(rest, pose)
        Vr = rest.vertices + tissue_offsets(rest.tissue, rest.normals, pose, tissue)
        with torch.no_grad():
            Vp = self._dqs(
                torch.from_numpy(Vr[None]),
                bone_weights=self._model.vertex_bone_weights[None],
                bone_indices=self._model.vertex_bone_indices[None],
                bone_transforms=torch.from_numpy(T[None]),
            )[0].cpu().numpy().astype(np.float64)
        root = T[0] @ np.append(rest.bone_heads[0], 1.0)
        t = np.array([-root[0], -root[1], -Vp[:, 2].min()])
        Vp = Vp + t
        T = T.copy()
        T[:, :3, 3] += t
        if heading_deg or offset[0] or offset[1]:
            G = np.eye(4)
            a = np.radians(heading_deg)
            G[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
            G[:2, 3] = offset
            Vp = Vp @ G[:3, :3].T + G[:3, 3]
            T = G @ T
            t = G[:3, :3] @ t + G[:3, 3]
        rots = np.stack([T[self._bone_index[PART_REP_BONE[p]], :3, :3] for p in PARTS])
        heads_h = np.c_[rest.bone_heads, np.ones(len(rest.bone_heads))]
        centres = np.stack([(T[self._bone_index[b]] @ heads_h[self._bone_index[b]])[:3]
                            for b in JOINT_CENTRE_BONES.values()])
        return PosedInstance(Vp, T, rots, centres, t)

    # -- topology-level truth (the same for every person) ----------------------------------

    @functools.cached_property
    def face_parts(self) -> np.ndarray:
        """(m,) part index of every triangle; every part is one connected patch."""
        return segment_faces(self.faces, self.bone_weights_dense, self.bone_labels)

    @functools.cached_property
    def landmark_vertices(self) -> np.ndarray:
        """(len(LANDMARK_NAMES),) vertex index of every named landmark."""
        return np.array([self.surface_vertex(bone, d, allowed) for bone, d, allowed in _LANDMARKS.values()],
                        dtype=np.int64)

    @functools.cached_property
    def _reference_rest(self) -> RestShape:
        return self.rest_shape(Phenotype(**POSE_SUBJECT))

    def surface_vertex(self, bone: str, direction, allowed_parts: tuple[str, ...], along: float = 0.0) -> int:
        """The vertex a landmark or marker sits on, found on the reference rest shape.

        From the centre (``bone``'s head, or ``along`` of the way to its segment end), the
        vertex of ``allowed_parts`` furthest along ``direction`` and close to that ray
        (score: distance along the ray minus 3x the distance from it).
        """
        rest = self._reference_rest
        vparts = self._vertex_parts
        b = self.bone(bone)
        c = rest.bone_heads[b] + along * (rest.bone_tails[b] - rest.bone_heads[b])
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        ok = np.isin(vparts, [PARTS.index(a) for a in allowed_parts])
        rel = rest.vertices - c
        dist = rel @ d
        perp = np.linalg.norm(rel - dist[:, None] * d, axis=1)
        score = np.where(ok & (dist > 0), dist - 3.0 * perp, -np.inf)
        return int(np.argmax(score))

    @functools.cached_property
    def _vertex_parts(self) -> np.ndarray:
        return vertex_parts(self.faces, self.face_parts, self.n_vertices)


@functools.lru_cache(maxsize=1)
def body_model() -> BodyModel:
    """The process-wide :class:`BodyModel` (built on first use)."""
    return BodyModel()


# ---------------------------------------------------------------------------------------------
# Data sets and their truth
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetTruth:
    """Everything only the simulation knows about a data set (evaluation reads it; the method never).

    Shapes: N instances, m triangles, 16 parts, K joint centres, L landmarks, Jp posed joints.
    """

    kind: str                        # "pose" or "body"
    names: tuple[str, ...]           # (N,) instance names (the mesh files are NAME.ply)
    pose_names: tuple[str, ...]      # (N,) library pose or random_### / perturbed stance
    face_parts: np.ndarray           # (m,) int part index per triangle
    part_rotations: np.ndarray       # (N, 16, 3, 3) from the anny rest pose
    joint_centres: np.ndarray        # (N, K, 3) m
    landmark_vertices: np.ndarray    # (L,) vertex indices
    pose_angles: np.ndarray          # (N, Jp, 3) degrees (flex, abduct, rotate)
    phenotypes: np.ndarray           # (N, 6) in PHENOTYPE_NAMES order
    local_changes: np.ndarray        # (N, n_local) values
    translations: np.ndarray         # (N, 3) m, placement applied after skinning
    tissue: float

    def save(self, path: str | Path) -> None:
        save_npz(
            path, kind=np.array(self.kind), names=np.array(self.names), pose_names=np.array(self.pose_names),
            face_parts=self.face_parts, part_rotations=self.part_rotations, joint_centres=self.joint_centres,
            landmark_vertices=self.landmark_vertices, pose_angles=self.pose_angles, phenotypes=self.phenotypes,
            local_changes=self.local_changes, translations=self.translations, tissue=np.array(self.tissue),
            part_names=np.array(PARTS), joint_names=np.array(list(JOINT_CENTRE_BONES)),
            landmark_names=np.array(LANDMARK_NAMES), posed_joint_names=np.array(P.JOINT_NAMES),
            phenotype_names=np.array(PHENOTYPE_NAMES),
        )

    @classmethod
    def load(cls, path: str | Path) -> "DatasetTruth":
        d = load_npz(path, required=("kind", "names", "face_parts", "part_rotations"))
        return cls(
            kind=str(d["kind"]), names=tuple(str(x) for x in d["names"]),
            pose_names=tuple(str(x) for x in d["pose_names"]), face_parts=d["face_parts"],
            part_rotations=d["part_rotations"], joint_centres=d["joint_centres"],
            landmark_vertices=d["landmark_vertices"], pose_angles=d["pose_angles"], phenotypes=d["phenotypes"],
            local_changes=d["local_changes"], translations=d["translations"], tissue=float(d["tissue"]),
        )

    def landmarks(self, vertices: np.ndarray) -> dict[str, np.ndarray]:
        """Named landmark positions on one instance's GT vertices (n, 3)."""
        return {n: vertices[i] for n, i in zip(LANDMARK_NAMES, self.landmark_vertices)}


def sample_body_phenotypes(n: int, rng: np.random.Generator, local_labels: list[str],
                           n_local: int = 12, local_scale: float = 0.35) -> list[Phenotype]:
    """``n`` adults alternating male/female, phenotypes uniform in :data:`BODY_RANGES`, and
    ``n_local`` random local shape changes each uniform in [-local_scale, local_scale]."""
    if n < 1:
        raise InputError(f"number of bodies must be >= 1, got {n}")
    out = []
    for i in range(n):
        female = i % 2 == 1
        gender = rng.uniform(0.85, 1.0) if female else rng.uniform(0.0, 0.15)
        vals = {k: rng.uniform(*r) for k, r in BODY_RANGES.items()}
        picks = rng.choice(len(local_labels), size=min(n_local, len(local_labels)), replace=False)
        local = {local_labels[j]: float(rng.uniform(-local_scale, local_scale)) for j in sorted(picks)}
        out.append(Phenotype(gender=float(gender), local_changes=local, **{k: float(v) for k, v in vals.items()}))
    return out


Progress = Callable[[str, int, int], None]


def _generate(model: BodyModel, kind: str, items: list[tuple[str, Phenotype, str, P.Pose]], tissue: float,
              out_dir: Path, progress: Progress | None) -> DatasetTruth:
    mesh_dir = out_dir / kind
    rots, centres, angles, phens, locs, trans, names, pose_names = [], [], [], [], [], [], [], []
    rest_cache: dict[int, RestShape] = {}
    for i, (name, ph, pose_name, pose) in enumerate(items):
        key = id(ph)
        rest = rest_cache.get(key)
        if rest is None:
            rest = rest_cache.setdefault(key, model.rest_shape(ph))
        inst = model.pose(rest, pose, tissue)
        save_ply(mesh_dir / f"{name}.ply", inst.vertices, model.faces)
        rots.append(inst.part_rotations)
        centres.append(inst.joint_centres)
        angles.append(P.pose_to_array(pose))
        phens.append(ph.values())
        lc = np.zeros(len(model.local_change_labels))
        for k, v in ph.local_changes.items():
            lc[model.local_change_labels.index(k)] = v
        locs.append(lc)
        trans.append(inst.translation)
        names.append(name)
        pose_names.append(pose_name)
        if progress:
            progress(kind, i + 1, len(items))
    return DatasetTruth(
        kind=kind, names=tuple(names), pose_names=tuple(pose_names), face_parts=model.face_parts,
        part_rotations=np.stack(rots), joint_centres=np.stack(centres), landmark_vertices=model.landmark_vertices,
        pose_angles=np.stack(angles), phenotypes=np.stack(phens), local_changes=np.stack(locs),
        translations=np.stack(trans), tissue=float(tissue),
    )


#: the most meshes of one data set (as the scenario files allow)
MAX_MESHES = 1000


#: how the body data set's people are drawn: "survey" (stature and BMI of a real adult population,
#: :mod:`scape_sim.population`) or "uniform" (anny's phenotype axes uniform in BODY_RANGES)
POPULATIONS = ("survey", "uniform")


def generate_datasets(out_dir: str | Path, n_poses: int = 70, n_bodies: int = 37, seed: int = 0,
                      tissue: float = 1.0, stance_jitter: float = 5.0, population: str = "survey",
                      progress: Progress | None = None) -> dict:
    """Write the pose and body data sets under ``out_dir``.

    ``population``: "survey" draws the body data set's adults from a real population's stature
    and BMI (:func:`scape_sim.population.sample_population`); "uniform" draws anny's phenotype
    axes uniformly within :data:`BODY_RANGES` (:func:`sample_body_phenotypes`).

    Layout: ``pose/pose_###.ply`` (pose_000 is the template pose), ``body/body_###.ply``,
    ``truth/pose.npz`` and ``truth/body.npz`` (:class:`DatasetTruth`), ``manifest.json``.
    The same arguments give byte-identical files. Returns the manifest.
    """
    from scape_core.validate import check_count, check_memory, check_real

    check_count("--poses", n_poses, 1, MAX_MESHES)
    check_count("--bodies", n_bodies, 0, MAX_MESHES)
    check_count("--seed", seed, 0, 2**63 - 1)
    check_real("--tissue", tissue, 0.0, 5.0)
    check_real("stance_jitter", stance_jitter, 0.0, 30.0)
    if population not in POPULATIONS:
        raise InputError(f"population: expected one of {', '.join(POPULATIONS)}, got {population!r}")
    out_dir = Path(out_dir)
    t0 = time.time()
    model = body_model()
    # the truth files hold every mesh's vertices and per-vertex data: about 10 float64 triples a vertex
    check_memory("--poses/--bodies", (n_poses + n_bodies) * model.n_vertices * 3 * 8 * 10,
                 f"{n_poses + n_bodies} meshes of {model.n_vertices} vertices")
    rng = np.random.default_rng(seed)
    pose_rng, body_rng, stance_rng = (np.random.default_rng(s) for s in rng.integers(0, 2**63, size=3))
    pose_person = Phenotype(**POSE_SUBJECT)
    pose_items = [(f"pose_{i:03d}", pose_person, pname, pose)
                  for i, (pname, pose) in enumerate(P.sample_poses(n_poses, pose_rng))]
    stance = P.named_pose("scan_stance")
    people = []
    if not n_bodies:
        bodies = []
    elif population == "survey":
        from scape_sim.population import sample_population

        people = sample_population(n_bodies, body_rng, model)
        bodies = [Phenotype(**p.phenotype) for p in people]
    else:
        bodies = sample_body_phenotypes(n_bodies, body_rng, model.local_change_labels)
    body_items = [(f"body_{i:03d}", ph, "scan_stance~", P.perturb_pose(stance, stance_rng, stance_jitter))
                  for i, ph in enumerate(bodies)]
    truths = {"pose": _generate(model, "pose", pose_items, tissue, out_dir, progress)}
    if body_items:
        truths["body"] = _generate(model, "body", body_items, tissue, out_dir, progress)
    for kind, truth in truths.items():
        truth.save(out_dir / "truth" / f"{kind}.npz")
    import anny

    manifest = {
        "generator": "scape_sim.subjects", "anny_version": anny.__version__, "topology": ANNY_TOPOLOGY,
        "seed": seed, "tissue": tissue, "stance_jitter_deg": stance_jitter, "population": population,
        "n_vertices": int(model.n_vertices), "n_faces": int(len(model.faces)),
        "parts": list(PARTS), "landmarks": list(LANDMARK_NAMES),
        "pose": {"meshes": [f"pose/{n}.ply" for n, *_ in pose_items], "pose_names": [p for _, _, p, _ in pose_items],
                 "phenotype": POSE_SUBJECT},
        "body": {"meshes": [f"body/{n}.ply" for n, *_ in body_items],
                 "phenotypes": [{k: getattr(ph, k) for k in PHENOTYPE_NAMES} | {"n_local_changes": len(ph.local_changes)}
                                for _, ph, _, _ in body_items],
                 **({"people": [{"sex": p.sex, "age_years": round(p.age_years, 1),
                                 "stature_m": round(p.height_m, 4), "bmi": round(p.bmi, 2)} for p in people]}
                    if people else {})},
        "template": "pose/pose_000.ply",
    }
    write_json(out_dir / "manifest.json", manifest)
    log.info("generated %d + %d meshes in %.1f s", len(pose_items), len(body_items), time.time() - t0)
    return manifest


def template_body(tissue: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of the pose subject in the template pose (the scanning stance), world convention."""
    model = body_model()
    rest = model.rest_shape(Phenotype(**POSE_SUBJECT))
    inst = model.pose(rest, P.named_pose("scan_stance"), tissue)
    return inst.vertices, model.faces

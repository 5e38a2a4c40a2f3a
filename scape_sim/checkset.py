"""Dev and sealed check sets of held-out cases, drawn from the varied world.

A case is a person of the survey population (:mod:`scape_sim.population`) in a pose, turned
to a heading relative to the sensor, with a single depth camera placed as a person would set it
up. Two kinds of set:

- ``hard``: hard poses (:data:`scape_sim.poses.HARD_POSE_LIBRARY`, jittered), any heading
  (uniform over the full circle);
- ``population``: the scanning stance (an A-pose, jittered), facing the sensor within 20 degrees:
  what a body-scan survey captures.

Two splits of each, from their own seeds: ``dev`` (:data:`DEV_SEED`, or any ``--seed``) is for
tuning; ``check`` (:data:`CHECK_SEED`) is sealed: its seed is fixed here, a set made with it
cannot be given another seed, and its figures are only reported, beside the dev figures, never
tuned on. Nobody in either is in a training data set (their own random streams).

``scape checkset --out DIR --kind hard --split check`` writes:

- ``DIR/cases/case_NN.ply``: each case's ground-truth mesh (world frame, turned to its heading);
- ``DIR/truth.npz``: part rotations, phenotypes, pose angles, headings (read only by evaluation);
- ``DIR/manifest.json``: split, kind, seed, the world's distribution and, per case, the person
  (sex, age, stature, BMI), the pose, the heading and the camera placement.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from scape_core.errors import InputError

#: the sealed check sets' seed: fixed, never tuned on
CHECK_SEED = 20261224
#: the dev sets' default seed
DEV_SEED = 1234
KINDS = ("hard", "population")
SPLITS = ("dev", "check")
#: version of the world's distribution below (a change makes new sets, never silently the same name)
WORLD_VERSION = 1


@dataclass(frozen=True)
class World:
    """How a set's cases are drawn (both kinds)."""

    #: single-camera placement: horizontal distance to the person (m), camera height (m), aim
    #: point height as a fraction of the person's stature, and the person's offset from the optical
    #: axis (m, either side)
    camera_distance_m: tuple[float, float] = (2.0, 3.2)
    camera_height_m: tuple[float, float] = (0.6, 1.6)
    aim_fraction: tuple[float, float] = (0.45, 0.6)
    lateral_m: float = 0.15
    #: hard kind: heading uniform over [0, 360) deg; population kind: within +-this of facing
    population_heading_deg: float = 20.0
    #: jitter of each joint angle (deg): hard poses, and the population kind's scanning stance
    hard_jitter_deg: float = 5.0
    stance_jitter_deg: float = 5.0
    tissue: float = 1.0


WORLD = World()


@dataclass(frozen=True)
class CheckCase:
    """One case, as :func:`load_check_set` returns it."""

    name: str
    vertices: np.ndarray          # (n, 3) m, world frame, turned to its heading
    faces: np.ndarray             # (m, 3)
    pose_name: str
    heading_deg: float
    placement: dict               # distance, height, aim_height, lateral (m)
    person: dict                  # sex, age_years, stature_m, bmi


def split_seed(split: str, seed: int | None) -> int:
    """The seed a split is drawn with: the sealed :data:`CHECK_SEED` for ``check`` (another seed is
    refused), ``seed`` or :data:`DEV_SEED` for ``dev``."""
    if split not in SPLITS:
        raise InputError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
    if split == "check":
        if seed is not None and seed != CHECK_SEED:
            raise InputError(f"--seed: the check split is sealed to seed {CHECK_SEED}; use --split dev for "
                             f"another seed (got {seed})")
        return CHECK_SEED
    return DEV_SEED if seed is None else int(seed)


def draw_cases(kind: str, n: int, seed: int, world: World = WORLD) -> list[dict]:
    """The random draws of ``n`` cases (no meshes): person, pose, heading, placement. Each
    quantity has its own random stream, so adding cases keeps the first ones."""
    from scape_sim import poses as P
    from scape_sim.population import sample_population
    from scape_sim.subjects import Phenotype, body_model

    if kind not in KINDS:
        raise InputError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    if not 1 <= n <= 1000:
        raise InputError(f"--cases: expected 1..1000, got {n}")
    streams = np.random.default_rng([seed, WORLD_VERSION, KINDS.index(kind)]).integers(0, 2**63, size=4)
    person_rng, pose_rng, heading_rng, camera_rng = (np.random.default_rng(s) for s in streams)
    people = sample_population(n, person_rng, body_model())
    if kind == "hard":
        poses = P.sample_hard_poses(n, pose_rng, jitter_deg=world.hard_jitter_deg)
        headings = heading_rng.uniform(0.0, 360.0, size=n)
    else:
        stance = P.named_pose("scan_stance")
        poses = [("scan_stance~", P.perturb_pose(stance, pose_rng, world.stance_jitter_deg)) for _ in range(n)]
        headings = heading_rng.uniform(-world.population_heading_deg, world.population_heading_deg, size=n) % 360.0
    cases = []
    for i in range(n):
        pers = people[i]
        cam = camera_rng.uniform(size=4)
        lo_d, hi_d = world.camera_distance_m
        lo_h, hi_h = world.camera_height_m
        lo_a, hi_a = world.aim_fraction
        placement = {"distance": lo_d + (hi_d - lo_d) * cam[0], "height": lo_h + (hi_h - lo_h) * cam[1],
                     "aim_height": pers.height_m * (lo_a + (hi_a - lo_a) * cam[2]),
                     "lateral": world.lateral_m * (2 * cam[3] - 1)}
        cases.append({"name": f"case_{i:02d}", "person": pers, "phenotype": Phenotype(**pers.phenotype), "pose_name": poses[i][0], "pose": poses[i][1],
                      "heading_deg": float(headings[i]), "placement": {k: float(v) for k, v in placement.items()}})
    return cases


def generate_check_set(out_dir: str | Path, kind: str = "hard", split: str = "check", n: int = 12,
                       seed: int | None = None, world: World = WORLD,
                       progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Write a set of ``n`` cases under ``out_dir`` (module docstring); returns the manifest.
    The same arguments give the same files."""
    from scape_core.io.files import save_npz, write_json
    from scape_core.io.mesh import save_ply
    from scape_sim import poses as P
    from scape_sim.subjects import ANNY_TOPOLOGY, PARTS, body_model

    seed = split_seed(split, seed)
    out = Path(out_dir)
    t0 = time.time()
    model = body_model()
    drawn = draw_cases(kind, n, seed, world)
    rots, angles, phens, records = [], [], [], []
    for i, c in enumerate(drawn):
        inst = model.pose(model.rest_shape(c["phenotype"]), c["pose"], world.tissue, heading_deg=c["heading_deg"])
        save_ply(out / "cases" / f"{c['name']}.ply", inst.vertices, model.faces)
        rots.append(inst.part_rotations)
        angles.append(P.pose_to_array(c["pose"]))
        phens.append(c["phenotype"].values())
        p = c["person"]
        records.append({"name": c["name"], "mesh": f"cases/{c['name']}.ply", "pose": c["pose_name"],
                        "heading_deg": round(c["heading_deg"], 3),
                        "placement": {k: round(v, 4) for k, v in c["placement"].items()},
                        "person": {"sex": p.sex, "age_years": round(p.age_years, 1), "stature_m": round(p.height_m, 4),
                                   "bmi": round(p.bmi, 2)}})
        if progress:
            progress(i + 1, n, "cases")
    save_npz(out / "truth.npz", part_rotations=np.stack(rots), pose_angles=np.stack(angles),
             phenotypes=np.stack(phens), headings_deg=np.array([c["heading_deg"] for c in drawn]),
             parts=np.array(PARTS))
    import anny

    manifest = {"generator": "scape_sim.checkset", "world_version": WORLD_VERSION, "kind": kind, "split": split,
                "seed": seed, "sealed": split == "check", "n_cases": n, "world": asdict(world),
                "anny_version": anny.__version__, "topology": ANNY_TOPOLOGY, "cases": records}
    write_json(out / "manifest.json", manifest)
    manifest["seconds"] = time.time() - t0
    return manifest


def load_check_set(folder: str | Path) -> tuple[dict, list[CheckCase]]:
    """(manifest, cases) of a set written by :func:`generate_check_set`; InputError naming the file
    and the field for anything missing or malformed."""
    import json

    from scape_core.io.mesh import load_mesh

    folder = Path(folder)
    mpath = folder / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise InputError(f"{mpath}: no manifest.json: not a check set (make one with `scape checkset --out {folder}`)")
    except (OSError, ValueError) as e:
        raise InputError(f"{mpath}: unreadable manifest ({e})")
    if not isinstance(manifest, dict) or manifest.get("generator") != "scape_sim.checkset":
        raise InputError(f"{mpath}: field 'generator': expected 'scape_sim.checkset' (a set made by `scape checkset`)")
    cases = []
    for j, rec in enumerate(manifest.get("cases", [])):
        try:
            V, F = load_mesh(folder / rec["mesh"])
            cases.append(CheckCase(name=rec["name"], vertices=V, faces=F, pose_name=rec["pose"],
                                   heading_deg=float(rec["heading_deg"]), placement=dict(rec["placement"]),
                                   person=dict(rec["person"])))
        except KeyError as e:
            raise InputError(f"{mpath}: cases[{j}] has no field {e}")
    if not cases:
        raise InputError(f"{mpath}: field 'cases': expected at least one case")
    return manifest, cases


def placed_rig(rig, case: CheckCase):
    """The rig as set up for one case: camera heads placed per the case (stripe-head rigs as they
    are: a whole-body scanner does not move)."""
    from scape_sim.scanner.rig import CameraHead

    if not any(isinstance(h, CameraHead) for h in rig.heads):
        return rig
    p = case.placement
    return rig.with_camera_placement(p["distance"], p["height"], p["aim_height"], p["lateral"])

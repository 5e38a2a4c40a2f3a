"""Scenario files: what to generate, scan, learn, complete and measure (TOML, validated).

A scenario is a TOML file whose top-level keys and tables map to :class:`Scenario`. A
table that is present enables its stage; the runner (:mod:`scape_sim.runner`) runs the
enabled stages in order. Unknown keys, wrong types and impossible values are rejected
before any work starts, with the file, the key and the allowed values. Paths in a
scenario resolve relative to the scenario file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scape_sim.config import ConfigError, load_toml, spec, to_dict


@dataclass(frozen=True)
class SubjectsConfig:
    """The ground-truth people (see :mod:`scape_sim.subjects`)."""

    poses: int = field(default=12, metadata=spec(min=1, max=1000, doc="poses in the pose data set (template first)"))
    bodies: int = field(default=8, metadata=spec(min=0, max=1000, doc="people in the body data set"))
    tissue: float = field(default=1.0, metadata=spec(min=0.0, max=5.0, doc="soft-tissue amplitude; 0 = plain DQS"))
    stance_jitter: float = field(default=5.0, metadata=spec(min=0.0, max=30.0,
                                                            doc="body data set stance perturbation (deg)"))
    population: str = field(default="survey", metadata=spec(
        choices=("survey", "uniform"),
        doc="how the body data set's adults are drawn: survey (a real population's stature and BMI) or uniform"))


@dataclass(frozen=True)
class ScanConfig:
    """The virtual scanner (scape_sim.scanner): which rig scans which data sets."""

    rig: str = field(default="cyberware_wbx", metadata=spec(
        doc="a rig name of scape_sim/rigs/ (cyberware_wbx, kinect_v1_front, wbx_single_head, front_back) "
            "or a .toml file relative to the scenario"))
    backend: str | None = field(default=None, metadata=spec(choices=("mitsuba", "open3d", "embreex"),
                                                            doc="ray caster; default: the fastest available"))
    variant: str = field(default="auto", metadata=spec(
        choices=("auto", "llvm_ad_rgb", "cuda_ad_rgb", "scalar_rgb"),
        doc="Mitsuba variant; auto: $SCAPE_MITSUBA_VARIANT, else cuda_ad_rgb on a GPU, else llvm_ad_rgb "
            "(one that fails its probe is an error)"))
    per_hit: str = field(default="auto", metadata=spec(
        choices=("auto", "drjit", "numpy"),
        doc="where the per-hit work runs: Dr.Jit kernels on the Mitsuba variant, or numpy (the reference); auto: "
            "drjit with Mitsuba on a JIT variant, else numpy (docs/scanner.md)"))
    noise: bool = field(default=True, metadata=spec(doc="false switches dropout, noise, mixed pixels, outliers off"))
    datasets: tuple[str, ...] = field(default=("pose", "body"), metadata=spec(choices=("pose", "body"),
                                                                             doc="which data sets to scan"))


@dataclass(frozen=True)
class RegisterConfig:
    """Template, hand markers, Correlated Correspondence, non-rigid registration (issue 4).

    ``stiff_passes``, ``fine_stiff_passes``, ``coarse_vertices`` and ``refine_passes`` set the
    fields of the same names in the registration's ``passes`` group
    (:class:`scape_core.registration.PassSchedule`), ``fail_distortion`` the one in its ``checks``
    group (:class:`scape_core.registration.FitChecks`); their defaults are the registration's.
    """

    template: str = field(default="scan", metadata=spec(
        choices=("scan", "oracle"), doc="scan: from the template-pose scan; oracle: the GT mesh (ablation)"))
    template_vertices: int = field(default=12500, metadata=spec(min=500, max=200000, doc="template size"))
    click_noise: float = field(default=0.01, metadata=spec(min=0.0, max=0.1, doc="hand-click noise RMS (m)"))
    cc: bool = field(default=True, metadata=spec(doc="Correlated Correspondence markers (else hand markers only)"))
    datasets: tuple[str, ...] = field(default=("pose",), metadata=spec(choices=("pose", "body")))
    max_scans: int = field(default=0, metadata=spec(min=0, doc="register only the first N scans (0 = all)"))
    stiff_passes: int = field(default=16, metadata=spec(
        min=0, max=40, doc="stiff Anderson-accelerated passes from the first fit, hand markers only; all but the "
                           "last fine_stiff_passes on the template's decimated proxy (~0.25 s each there, ~0.9 s "
                           "on the full template)"))
    fine_stiff_passes: int = field(default=2, metadata=spec(
        min=0, max=40, doc="with a proxy, the last this many stiff passes run on the full template"))
    coarse_vertices: int = field(default=3000, metadata=spec(
        min=0, max=200000, doc="the template proxy's size for the stiff passes (0 = no proxy: every pass on the "
                               "full template)"))
    refine_passes: int = field(default=1, metadata=spec(
        min=0, max=5, doc="then the whole registration schedule again from the fit, hand markers only (~1 s each)"))
    fail_distortion: float = field(default=0.07, metadata=spec(
        min=0.0, min_exclusive=True,
        doc="a fit whose distortion of the template exceeds this is reported unconverged (docs/registration.md)"))


class MeshSources:
    """What a learning stage learns from, its ``meshes`` key: ``ground_truth``, ``registered`` or
    both; ``SECTION`` names the table in errors."""

    SECTION = ""

    @property
    def sources(self) -> tuple[str, ...]:
        """``meshes`` as a tuple (a single string is one source)."""
        return (self.meshes,) if isinstance(self.meshes, str) else tuple(self.meshes)

    def validate(self) -> None:
        if not self.sources:
            raise ConfigError(f"{self.SECTION}.meshes: needs ground_truth, registered or both")
        if len(set(self.sources)) != len(self.sources):
            raise ConfigError(f"{self.SECTION}.meshes: names a source twice")


@dataclass(frozen=True)
class PoseModelConfig(MeshSources):
    """Skeleton and SCAPE pose model (scape_core.model.skeleton, pose_model), evaluated on held-out poses."""

    SECTION = "pose_model"
    meshes: str | tuple[str, ...] = field(default="ground_truth", metadata=spec(
        choices=("ground_truth", "registered"),
        doc="what the model learns from: ground_truth, the GT meshes (oracle registration); registered, the "
            "register stage's meshes of the pose data set (needs [register] with every pose scan); or both, "
            "[\"ground_truth\", \"registered\"] (the registered figures under pose_model.registered.*)"))
    parts: int = field(default=16, metadata=spec(min=2, max=40, doc="rigid parts of the skeleton"))
    heldout: int = field(default=4, metadata=spec(min=1, max=100, doc="poses held out for evaluation"))

    def check_registered(self, scn: Scenario) -> None:
        """With registered meshes: the register stage must register every pose scan the split needs
        (all of them: the held-out split is drawn over every pose)."""
        if "registered" not in self.sources:
            return
        reg = scn.register
        if reg is None:
            raise ConfigError("pose_model.meshes: registered needs the [register] stage (its pose registrations)")
        if "pose" not in reg.datasets or (scn.scan is not None and "pose" not in scn.scan.datasets):
            raise ConfigError("pose_model.meshes: registered needs scan.datasets and register.datasets to "
                              "include \"pose\"")
        n = scn.subjects.poses
        # the register stage takes the first max_scans scans of its datasets, in their order
        before = scn.subjects.bodies if reg.datasets[0] != "pose" else 0
        n_reg = min(max(reg.max_scans - before, 0), n) if reg.max_scans else n
        if n_reg < n:
            raise ConfigError(f"pose_model.meshes: registered learns from the registrations of all "
                              f"{n} pose scans ({n - self.heldout} training poses, at least 7, and "
                              f"{self.heldout} held out) but register.max_scans = {reg.max_scans} registers "
                              f"only {n_reg} of them; set register.max_scans = 0 (all) or >= {n + before}")


@dataclass(frozen=True)
class CompletionConfig(MeshSources):
    """Body-shape model + shape completion of held-out people in held-out poses (issue 6)."""

    SECTION = "completion"
    meshes: str | tuple[str, ...] = field(default="ground_truth", metadata=spec(
        choices=("ground_truth", "registered"),
        doc="what the shape space learns from: ground_truth, the GT body meshes on the GT pose model (oracle "
            "registration); registered, the register stage's registrations of the body data set on the pose model "
            "learned from registrations (needs [register] with every body scan and pose_model.meshes with "
            "registered); or both, [\"ground_truth\", \"registered\"] (the registered figures under "
            "completion.registered.*)"))
    components: int = field(default=10, metadata=spec(min=1, max=100, doc="PCA components of the shape space"))
    cases: int = field(default=1, metadata=spec(min=1, max=100, doc="held-out people (each in a held-out pose)"))
    inputs: tuple[str, ...] = field(default=("markers", "wbx+markers"), metadata=spec(
        choices=("markers", "wbx", "wbx+markers", "kinect", "kinect+markers"),
        doc="what completion gets: the 52 markers, a scan (WBX or Kinect front), or both"))
    marker_noise: float = field(default=0.01, metadata=spec(min=0.0, max=0.1, doc="marker noise sigma (m)"))
    baselines: bool = field(default=True, metadata=spec(doc="mean shape, screened Poisson, nricp_amberg"))
    baseline_cases: int | None = field(default=None, metadata=spec(
        min=1, max=100, doc="the first N cases also run the baselines (default: every case); "
                            "nricp_amberg takes about 40 s a scan"))

    def check_sources(self, scn: Scenario) -> None:
        """Each source of the shape space needs the pose model learned from the same source; the
        registered one needs every body scan registered. The animation and the sweep use the
        GT-topology model (completion/model.npz), so they need ground_truth among the sources."""
        pm = scn.pose_model.sources
        for src in self.sources:
            if src not in pm:
                raise ConfigError(f"completion.meshes: {src} needs pose_model.meshes to include {src!r} "
                                  f"(the shape space sits on the pose model learned from the same meshes)")
        if "registered" not in self.sources:
            return
        if "ground_truth" not in self.sources and (scn.animation is not None
                                                    or (scn.sweep is not None and scn.sweep.complete)):
            raise ConfigError("completion.meshes: [animation] and [sweep] use the GT-topology model; use "
                              "meshes = [\"ground_truth\", \"registered\"]")
        reg = scn.register
        if reg is None or "body" not in reg.datasets or (scn.scan is not None and "body" not in scn.scan.datasets):
            raise ConfigError("completion.meshes: registered needs scan.datasets and register.datasets to include "
                              "\"body\" (the registrations of the body data set)")
        if reg.max_scans:
            n = scn.subjects.bodies + (scn.subjects.poses if "pose" in reg.datasets else 0)
            if reg.max_scans < n:
                raise ConfigError(f"completion.meshes: registered learns from the registrations of all "
                                  f"{scn.subjects.bodies} body scans but register.max_scans = {reg.max_scans} "
                                  f"stops before them; set register.max_scans = 0 (all) or >= {n}")


@dataclass(frozen=True)
class AnimationConfig:
    """Mocap-driven animation of a person in neither training set (issue 7)."""

    motions: tuple[str, ...] = field(default=("walk",), metadata=spec(
        choices=("walk", "arm_swings", "squat", "turn"), doc="GT motions captured and animated"))
    fps: float = field(default=30.0, metadata=spec(min=1.0, max=240.0, doc="capture frame rate"))
    noise_sigma: float = field(default=0.002, metadata=spec(min=0.0, doc="marker noise sigma (m)"))
    slide_sigma: float = field(default=0.004, metadata=spec(min=0.0, doc="skin-sliding sigma (m)"))
    dropout_rate: float = field(default=0.05, metadata=spec(min=0.0, doc="dropouts per marker-second"))
    shape_frames: int = field(default=3, metadata=spec(min=0, max=50, doc="frames used to estimate the shape"))


@dataclass(frozen=True)
class OccluderConfig:
    """An object placed in the scan volume (m)."""

    kind: str = field(default="box", metadata=spec(choices=("box", "cylinder", "pole")))
    center: tuple[float, ...] = field(default=(0.0, -0.45, 1.0), metadata=spec(doc="x, y, z (m)"))
    size: tuple[float, ...] = field(default=(0.1, 0.1, 0.1), metadata=spec(min=0.0, doc="box extents (m)"))
    radius: float = field(default=0.02, metadata=spec(min=0.0, doc="cylinder/pole radius (m)"))
    height: float = field(default=2.0, metadata=spec(min=0.0, doc="cylinder/pole height (m)"))

    def validate(self) -> None:
        if len(self.center) != 3 or len(self.size) != 3:
            raise ConfigError("center and size need 3 values (x, y, z)")


@dataclass(frozen=True)
class SweepLevel:
    """One level of a sweep: a rig variation."""

    name: str = field(default="level", metadata=spec(doc="shown in tables and plots"))
    rig: str = field(default="cyberware_wbx", metadata=spec(doc="rig name or .toml file"))
    heads: tuple[str, ...] | None = field(default=None, metadata=spec(doc="heads left on (default: all)"))
    fov: float = field(default=1.0, metadata=spec(min=0.0, max=1.0, min_exclusive=True,
                                                   doc="central fraction of each head's field of view"))
    occluders: tuple[OccluderConfig, ...] = field(default=(), metadata=spec(doc="objects in the scene"))
    noise_sigma: float | None = field(default=None, metadata=spec(min=0.0, doc="range noise sigma (m); default rig's"))
    camera_distance: float | None = field(default=None, metadata=spec(
        min=0.3, max=10.0, doc="depth-camera rigs: the camera this far (m, horizontally) from the person, as a person "
                               "sets it up (default: the rig's placement); with camera_height and camera_aim"))
    camera_height: float = field(default=1.2, metadata=spec(min=0.0, max=4.0,
                                                            doc="with camera_distance: the camera's height (m)"))
    camera_aim: float = field(default=0.52, metadata=spec(
        min=0.0, max=1.5, doc="with camera_distance: the aim point's height as a fraction of the person's stature"))


@dataclass(frozen=True)
class SweepConfig:
    """A grid of independent cases (levels x subjects x poses x headings), run in parallel on dask."""

    kind: str = field(default="occlusion", metadata=spec(choices=("occlusion", "noise")))
    levels: tuple[SweepLevel, ...] = field(default=(SweepLevel(),), metadata=spec(doc="the sweep's levels"))
    subjects: int = field(default=2, metadata=spec(min=1, max=100, doc="held-out people per level"))
    poses: tuple[str, ...] = field(default=("heldout_0", "heldout_1"), metadata=spec(
        doc="heldout_K (a pose sampled apart from every data set, difficulty \"library mix\"), hard_K (the "
            "K-th pose of the hard-pose stream, \"hard\") or a library pose name (\"library\"); one sweep "
            "may mix them"))
    scheduler: str = field(default="local", metadata=spec(
        doc="serial, local, or cluster (the address from scape run --scheduler or DASK_SCHEDULER_ADDRESS)"))
    workers: int = field(default=2, metadata=spec(min=1, max=256, doc="local dask worker processes"))
    complete: bool = field(default=True, metadata=spec(
        doc="complete every scan with the run's SCAPE model (needs the shape_model stage)"))
    markers: bool = field(default=True, metadata=spec(
        doc="complete each scan with noisy markers from the model's marker map as well (true); false: "
            "from the scan alone (marker-free: the automatic initialisation finds the pose)"))
    headings: tuple[float, ...] | str = field(default=(0.0,), metadata=spec(
        min=-360.0, max=360.0,
        doc="the person's heading relative to the rig (deg about the vertical axis; 0 = facing -y): a list "
            "of numbers in [-360, 360], or \"full_circle\": n_headings evenly spaced over 360 deg from a "
            "seeded random offset"))
    n_headings: int = field(default=4, metadata=spec(min=1, max=72, doc="headings of \"full_circle\""))

    @staticmethod
    def pose_difficulty(pose: str) -> str:
        """A sweep pose's difficulty label: ``heldout_K`` -> "library mix" (library mixes plus
        jitter), ``hard_K`` -> "hard" (the hard-pose stream), a library pose name -> "library"."""
        if pose.startswith("heldout_") and pose[8:].isdigit():
            return "library mix"
        if pose.startswith("hard_") and pose[5:].isdigit():
            return "hard"
        return "library"

    def heading_list(self, seed: int) -> list[float]:
        """The sweep's headings (deg): the list as given, or for ``"full_circle"`` ``n_headings``
        evenly spaced over 360 deg from an offset in [0, 360 / n_headings) drawn from ``seed``
        (the sweep stage's), so the cases do not sit on a lattice of the rig's symmetry."""
        if isinstance(self.headings, str):
            import numpy as np

            step = 360.0 / self.n_headings
            offset = float(np.random.default_rng([int(seed) % (2**31), 36011]).uniform(0.0, step))
            return [round(offset + i * step, 3) for i in range(self.n_headings)]
        return [float(h) for h in self.headings]

    def validate(self) -> None:
        if isinstance(self.headings, str):
            if self.headings != "full_circle":
                raise ConfigError(f"sweep.headings: {self.headings!r} is not allowed; allowed: a list of numbers "
                                  f"(deg, in [-360, 360]) or \"full_circle\"")
        else:
            if not self.headings:
                raise ConfigError("sweep.headings: needs at least one heading (default: [0.0])")
            turns = [h % 360.0 for h in self.headings]
            if len(set(turns)) != len(turns):
                raise ConfigError(f"sweep.headings: {list(self.headings)} names a heading twice (modulo 360 deg)")
        if self.scheduler not in ("serial", "local", "cluster"):
            hint = (" (a scenario file may not name a network address: use scheduler = \"cluster\" and give "
                    "the address to scape run --scheduler, or set DASK_SCHEDULER_ADDRESS)"
                    if "://" in self.scheduler or ":" in self.scheduler else "")
            raise ConfigError(f"scheduler: {self.scheduler!r} is not allowed; allowed: serial, local, cluster{hint}")
        names = [lv.name for lv in self.levels]
        if len(set(names)) != len(names):
            raise ConfigError("levels: every level needs its own name")
        from scape_sim.poses import POSE_LIBRARY

        if not self.poses:
            raise ConfigError("sweep.poses: needs at least one pose (default: [\"heldout_0\", \"heldout_1\"])")
        bad = [p for p in self.poses if p not in POSE_LIBRARY and self.pose_difficulty(p) == "library"]
        if bad:
            raise ConfigError(f"sweep.poses: unknown pose(s) {', '.join(bad)}; allowed: heldout_K, hard_K "
                              f"(K = 0, 1, ...) or {', '.join(sorted(POSE_LIBRARY))}")
        if len(set(self.poses)) != len(self.poses):
            raise ConfigError(f"sweep.poses: {list(self.poses)} names a pose twice")


@dataclass(frozen=True)
class ReportConfig:
    """The HTML report."""

    renders: int = field(default=6, metadata=spec(min=0, max=40, doc="meshes rendered per data set"))
    image_width: int = field(default=240, metadata=spec(min=64, max=2048, doc="render width (px)"))
    image_height: int = field(default=360, metadata=spec(min=64, max=2048, doc="render height (px)"))
    spp: int = field(default=32, metadata=spec(min=1, max=1024, doc="samples per pixel (mitsuba)"))


@dataclass(frozen=True)
class Scenario:
    """A whole run. ``seed`` seeds every stage (each derives its own stream from it)."""

    name: str = field(default="scenario", metadata=spec(doc="shown in the report"))
    description: str = field(default="", metadata=spec(doc="one paragraph for the report"))
    seed: int = field(default=0, metadata=spec(min=0, max=2**63 - 1, doc="master random seed"))
    subjects: SubjectsConfig = field(default_factory=SubjectsConfig)
    scan: ScanConfig | None = None
    register: RegisterConfig | None = None
    pose_model: PoseModelConfig | None = None
    completion: CompletionConfig | None = None
    animation: AnimationConfig | None = None
    sweep: SweepConfig | None = None
    report: ReportConfig = field(default_factory=ReportConfig)
    source: str = field(default="", metadata=spec(doc="(set by the loader) the scenario file"))

    def validate(self) -> None:
        if self.completion is not None and (self.pose_model is None or self.subjects.bodies < 2):
            raise ConfigError("completion: needs the [pose_model] stage and subjects.bodies >= 2 (the shape space)")
        if self.animation is not None and self.completion is None:
            raise ConfigError("animation: needs the [completion] stage (its model with a shape space and marker map)")
        if self.sweep is not None and self.sweep.complete and self.completion is None:
            raise ConfigError("sweep.complete: needs the [completion] stage (its SCAPE model); "
                              "add [completion] or set complete = false")
        if self.register is not None and self.scan is None:
            raise ConfigError("register: needs the [scan] stage (it registers the scans)")
        if self.pose_model is not None and self.subjects.poses - self.pose_model.heldout < 7:
            raise ConfigError(f"pose_model.heldout: {self.pose_model.heldout} leaves fewer than 7 training poses "
                              f"of subjects.poses = {self.subjects.poses}; the regression has 7 coefficients "
                              f"per entry and needs at least 7")
        if self.pose_model is not None:
            self.pose_model.check_registered(self)
        if self.completion is not None:
            self.completion.check_sources(self)
        if not self.name.strip():
            raise ConfigError("name: must not be empty")
        if any(c in self.name for c in "/\\\0"):
            raise ConfigError("name: must not contain path separators")

    def to_dict(self) -> dict:
        d = to_dict(self)
        d.pop("source", None)
        return d


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file; ConfigError names the file and key on any problem."""
    import dataclasses

    path = Path(path)
    scn = load_toml(path, Scenario)
    scn = dataclasses.replace(scn, source=str(path.resolve()))
    check_rigs(scn, where=str(path))
    return scn


def check_rigs(scn: Scenario, where: str) -> None:
    """Load every rig the scenario names (``scan.rig``, ``sweep.levels[i].rig`` and its heads), so
    a bad rig fails before any work starts; ConfigError names the scenario file and the key."""
    from scape_sim.scanner.rig import RigError, load_rig

    items: list[tuple[str, str, tuple[str, ...] | None, Any]] = []
    if scn.scan is not None:
        items.append(("scan.rig", scn.scan.rig, None, None))
    if scn.sweep is not None:
        items += [(f"sweep.levels[{i}].rig", lv.rig, lv.heads, lv) for i, lv in enumerate(scn.sweep.levels)]
    for key, value, heads, lv in items:
        try:
            rig = load_rig(resolve_rig(scn, value))
            if heads:
                rig = rig.with_heads(list(heads))
            if lv is not None and lv.camera_distance is not None:   # a rig with a camera head, placeable
                rig.with_camera_placement(lv.camera_distance, lv.camera_height, 1.0)
        except RigError as exc:
            raise ConfigError(f"{where}: {key}: {exc}") from None


def resolve_rig(scn: Scenario, value: str) -> str:
    """A rig name stays a name; a value ending in .toml is a path relative to the scenario."""
    return str(resolve_path(scn, value)) if value.endswith(".toml") else value


def resolve_path(scn: Scenario, value: str) -> Path:
    """A path from a scenario, relative to the scenario file's folder."""
    base = Path(scn.source).parent if scn.source else Path.cwd()
    p = Path(value)
    return p if p.is_absolute() else (base / p).resolve()

"""Scanner rigs as data: ``scape_sim/rigs/*.toml`` (package data) validated into frozen dataclasses.

A rig is a scan volume, a set of heads (laser-stripe heads that sweep down the body
together, or pinhole depth cameras), the physics switches and the noise model, plus
optional occluder objects. Every key is checked: unknown keys, wrong types and values
out of range raise :class:`RigError` naming the file, the key and what is allowed.
See ``docs/scanner.md`` for the meaning of every key and ``scape_sim/rigs/`` for the rigs.

World frame: metres, z up, the floor is z = 0, the subject stands centred at x = y = 0
facing -y (the subject's left is +x).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from scape_core.errors import InputError

#: the rigs shipped with the package (``scape_sim/rigs/*.toml``, package data: in the wheel too)
RIGS_DIR = Path(str(resources.files("scape_sim") / "rigs"))


#: peak memory of one scan per primary ray (bytes; measured about 256 on a four-head WBX scan)
BYTES_PER_RAY = 300


class RigError(InputError):
    """A rig file that does not validate (names the file, the key and the allowed values)."""


# ----------------------------------------------------------------------------- types
@dataclass(frozen=True)
class Volume:
    """Scan volume: a vertical cylinder about the z axis. Returns outside it are voided."""

    radius: float = 0.6          # m
    z_min: float = 0.0           # m
    z_max: float = 2.0           # m


@dataclass(frozen=True)
class Sweep:
    """The vertical sweep shared by all stripe heads: one profile every ``z_step``."""

    z_top: float = 2.0           # m, first profile
    z_bottom: float = 0.0        # m, last profile (inclusive)
    z_step: float = 0.002        # m between profiles

    @property
    def n_profiles(self) -> int:
        return int(math.floor((self.z_top - self.z_bottom) / self.z_step + 1e-9)) + 1


@dataclass(frozen=True)
class StripeHead:
    """A Cyberware-style head: a horizontal laser fan, two cameras above and below.

    The laser sits at ``position`` (x, y) at the current sweep height and fans
    ``samples`` rays across ``stripe_width`` metres measured at ``look_at``; the
    cameras sit ``d * tan(triangulation_angle_deg)`` above and below the laser,
    ``d`` being the horizontal distance from the head to ``look_at``.
    """

    name: str
    position: tuple[float, float]
    look_at: tuple[float, float] = (0.0, 0.0)
    samples: int = 512
    stripe_width: float = 1.2
    triangulation_angle_deg: float = 15.0
    near: float = 0.2
    far: float = 2.5
    enabled: bool = True
    kind: str = "stripe"

    @property
    def standoff(self) -> float:
        return math.hypot(self.look_at[0] - self.position[0], self.look_at[1] - self.position[1])

    @property
    def baseline(self) -> float:
        """Vertical laser-to-camera offset (m)."""
        return self.standoff * math.tan(math.radians(self.triangulation_angle_deg))


@dataclass(frozen=True)
class CameraHead:
    """A pinhole depth camera (structured light: the projector is the second view).

    Pixel (row v, col u) looks along ``((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1)`` in
    the camera frame (x right, y down, z forward). ``projector_offset`` is the
    projector's position in that frame (m); a pixel is valid where the projector
    lights the point the camera sees.
    """

    name: str
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    width: int = 640
    height: int = 480
    fx: float = 580.0
    fy: float = 580.0
    cx: float = 320.0
    cy: float = 240.0
    projector_offset: tuple[float, float, float] = (0.075, 0.0, 0.0)
    near: float = 0.8
    far: float = 4.0
    enabled: bool = True
    kind: str = "camera"


@dataclass(frozen=True)
class Physics:
    """Which physical effects are simulated, each with its parameters."""

    triangulation_shadowing: bool = True   # valid only where a camera/projector sees the lit point
    dropout: bool = True                   # returns lost with probability growing with incidence
    dropout_base: float = 0.001            # probability at normal incidence
    dropout_start_deg: float = 60.0        # incidence where the extra dropout starts
    dropout_end_deg: float = 85.0          # incidence where every return is lost
    mixed_pixels: bool = True              # returns between fore- and background at depth jumps
    mixed_pixel_jump: float = 0.02         # m, range jump between grid neighbours
    mixed_pixel_prob: float = 0.5          # probability that an edge sample is mixed
    outliers: bool = True                  # rare returns anywhere along the ray
    outlier_rate: float = 1e-4
    out_of_volume_void: bool = True        # returns outside the scan volume are voided
    floor: bool = True                     # an opaque floor at z = floor_z: no view from below it
    floor_z: float = 0.0                   # m


@dataclass(frozen=True)
class Noise:
    """Range noise and quantization.

    ``model = "laser"``: Gaussian noise along the ray,
    ``sigma = range_sigma * (r / reference_range)**range_power / cos(theta)**incidence_power``
    (cos clipped at 0.1), then the range is rounded to ``quantization`` m.
    ``model = "nguyen2012"``: the Kinect v1 model of Nguyen, Izadi and Lovell (2012):
    axial ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2`` m (+ ``0.0001 / sqrt(z) * theta^2 /
    (pi/2 - theta)^2`` above 60 degrees), lateral ``0.8 + 0.035 theta / (pi/2 - theta)``
    pixels, and disparity quantization in 1/``subpixel`` pixel steps with ``baseline``.
    """

    model: str = "laser"
    range_noise: bool = True
    range_sigma: float = 0.001
    reference_range: float = 1.0
    range_power: float = 2.0
    incidence_power: float = 0.5
    quantization: bool = True
    quantization_step: float = 0.0001
    lateral_noise: bool = True
    baseline: float = 0.075
    subpixel: int = 8


@dataclass(frozen=True)
class Occluder:
    """An object in the scene: ``box`` (centre, size) or ``cylinder``/``pole`` (vertical)."""

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float] = (0.1, 0.1, 0.1)   # box extents (m)
    radius: float = 0.02                                  # cylinder / pole (m)
    height: float = 2.0                                   # cylinder / pole (m), centred on center[2]


@dataclass(frozen=True)
class Rig:
    """A whole scanner: heads, volume, sweep, physics, noise and occluders."""

    name: str
    description: str
    volume: Volume
    sweep: Sweep
    heads: tuple[StripeHead | CameraHead, ...]
    physics: Physics = field(default_factory=Physics)
    noise: Noise = field(default_factory=Noise)
    occluders: tuple[Occluder, ...] = ()
    source: str = ""

    @property
    def enabled_heads(self) -> tuple[StripeHead | CameraHead, ...]:
        return tuple(h for h in self.heads if h.enabled)

    @property
    def n_rays(self) -> int:
        """Primary rays of one scan with the enabled heads (profiles x samples, or pixels)."""
        return sum(self.sweep.n_profiles * h.samples if isinstance(h, StripeHead) else h.width * h.height
                   for h in self.enabled_heads)

    @property
    def nominal_spacing(self) -> float:
        """Largest nominal sample spacing (m) of the enabled heads at their look-at point."""
        out = 0.0
        for h in self.enabled_heads:
            if isinstance(h, StripeHead):
                out = max(out, self.sweep.z_step, h.stripe_width / h.samples)
            else:
                d = math.dist(h.position, h.look_at)
                out = max(out, d / h.fx, d / h.fy)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON sidecars)."""
        return dataclasses.asdict(self)

    # -- variations for robustness scenarios --------------------------------------
    def with_heads(self, names: list[str] | tuple[str, ...]) -> "Rig":
        """Only the named heads switched on (InputError for an unknown name)."""
        known = [h.name for h in self.heads]
        bad = [n for n in names if n not in known]
        if bad:
            raise RigError(f"rig {self.name}: unknown head(s) {', '.join(bad)} (allowed: {', '.join(known)})")
        return replace(self, heads=tuple(replace(h, enabled=h.name in names) for h in self.heads))

    def with_fov(self, fraction: float) -> "Rig":
        """Field of view limited to the central ``fraction`` (0, 1] of every head, same spacing."""
        if not (0.0 < fraction <= 1.0):
            raise RigError(f"rig {self.name}: fov fraction {fraction} must be in (0, 1]")
        heads = []
        for h in self.heads:
            if isinstance(h, StripeHead):
                n = max(1, int(round(h.samples * fraction)))
                heads.append(replace(h, samples=n, stripe_width=h.stripe_width * n / h.samples))
            else:
                w = max(1, int(round(h.width * fraction)))
                hh = max(1, int(round(h.height * fraction)))
                heads.append(replace(h, width=w, height=hh, cx=h.cx - (h.width - w) / 2, cy=h.cy - (h.height - hh) / 2))
        return replace(self, heads=tuple(heads))

    def with_camera_placement(self, distance: float, height: float, aim_height: float,
                              lateral: float = 0.0) -> "Rig":
        """Every camera head moved as a person sets a depth camera up: at ``distance`` m from the
        vertical axis through the subject (horizontally, along the head's present direction from
        that axis), ``height`` m above the floor, aimed at the point ``aim_height`` m up that axis,
        the subject standing ``lateral`` m to the camera's right of the optical axis (the camera
        slides left by that much, still looking straight ahead). Stripe heads are fixed in a
        whole-body scanner and stay where they are."""
        for name, value, lo, hi in (("distance", distance, 0.3, 10.0), ("height", height, 0.0, 4.0),
                                    ("aim_height", aim_height, 0.0, 4.0), ("lateral", lateral, -2.0, 2.0)):
            if not (isinstance(value, _NUM) and math.isfinite(value) and lo <= value <= hi):
                raise RigError(f"rig {self.name}: camera placement {name} = {value!r}: expected metres in [{lo}, {hi}]")
        if not any(isinstance(h, CameraHead) for h in self.heads):
            raise RigError(f"rig {self.name}: camera placement needs a camera head; this rig has stripe heads only")
        heads = []
        for h in self.heads:
            if not isinstance(h, CameraHead):
                heads.append(h)
                continue
            dx, dy = h.position[0], h.position[1]
            r = math.hypot(dx, dy)
            ux, uy = (dx / r, dy / r) if r > 1e-9 else (0.0, -1.0)     # from the axis toward the camera
            sx, sy = -uy, ux                                          # the camera's right (horizontal)
            off = -lateral
            pos = (ux * distance + sx * off, uy * distance + sy * off, float(height))
            aim = (sx * off, sy * off, float(aim_height))
            heads.append(replace(h, position=pos, look_at=aim))
        return replace(self, heads=tuple(heads))

    def with_occluders(self, occluders: tuple[Occluder, ...] | list[Occluder]) -> "Rig":
        return replace(self, occluders=tuple(self.occluders) + tuple(occluders))

    def noise_free(self, keep_shadowing: bool = True) -> "Rig":
        """Every stochastic effect off (dropout, noise, quantization, mixed pixels, outliers)."""
        return replace(
            self,
            physics=replace(self.physics, dropout=False, mixed_pixels=False, outliers=False,
                            triangulation_shadowing=self.physics.triangulation_shadowing and keep_shadowing),
            noise=replace(self.noise, range_noise=False, quantization=False, lateral_noise=False),
        )


# ------------------------------------------------------------------------ validation
_NUM = (int, float)


def _fmt_key(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, key: str, msg: str) -> None:
        raise RigError(f"{self.source}: {_fmt_key(where, key)}: {msg}")

    def table(self, where: str, data: Any, cls, extra: dict[str, Any] | None = None,
              required: tuple[str, ...] = ()) -> Any:
        if not isinstance(data, dict):
            raise RigError(f"{self.source}: {where}: expected a table, got {type(data).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("kind",) or cls is Occluder}
        allowed = sorted(fields)
        for key in data:
            if key not in fields:
                self.fail(where, key, f"unknown key (allowed: {', '.join(allowed)})")
        for key in required:
            if key not in data:
                self.fail(where, key, "missing (required)")
        kwargs = dict(extra or {})
        for key, value in data.items():
            kwargs[key] = self.value(where, key, value, fields[key])
        return cls(**kwargs)

    def value(self, where: str, key: str, value: Any, f: dataclasses.Field) -> Any:
        typ = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if typ == "bool":
            if not isinstance(value, bool):
                self.fail(where, key, f"{value!r} must be true or false")
            return value
        if typ == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(where, key, f"{value!r} must be an integer")
            return value
        if typ == "float":
            if isinstance(value, bool) or not isinstance(value, _NUM) or not math.isfinite(value):
                self.fail(where, key, f"{value!r} must be a finite number")
            return float(value)
        if typ == "str":
            if not isinstance(value, str):
                self.fail(where, key, f"{value!r} must be a string")
            return value
        if typ.startswith("tuple[float"):
            n = typ.count("float")
            if (not isinstance(value, list) or len(value) != n
                    or not all(isinstance(x, _NUM) and not isinstance(x, bool) and math.isfinite(x) for x in value)):
                self.fail(where, key, f"{value!r} must be a list of {n} finite numbers")
            return tuple(float(x) for x in value)
        raise AssertionError(f"unhandled field type {typ}")  # pragma: no cover


def _positive(chk: _Checker, where: str, obj: Any, keys: tuple[str, ...], allow_zero: bool = False) -> None:
    for k in keys:
        v = getattr(obj, k)
        if v < 0 or (v == 0 and not allow_zero):
            chk.fail(where, k, f"{v} must be {'>= 0' if allow_zero else '> 0'}")


def _unit(chk: _Checker, where: str, obj: Any, keys: tuple[str, ...]) -> None:
    for k in keys:
        v = getattr(obj, k)
        if not (0.0 <= v <= 1.0):
            chk.fail(where, k, f"{v} must be in [0, 1]")


_TOP_KEYS = ("name", "description", "volume", "sweep", "head", "physics", "noise", "occluder")
_NOISE_MODELS = ("laser", "nguyen2012")
_HEAD_KINDS = ("stripe", "camera")
_OCCLUDER_KINDS = ("box", "cylinder", "pole")


def rig_from_dict(data: dict[str, Any], source: str = "<rig>") -> Rig:
    """Validate a parsed TOML table into a :class:`Rig` (RigError naming source and key)."""
    chk = _Checker(source)
    for key in data:
        if key not in _TOP_KEYS:
            chk.fail("", key, f"unknown key (allowed: {', '.join(_TOP_KEYS)})")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        chk.fail("", "name", "missing or not a non-empty string")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        chk.fail("", "description", "must be a string")
    volume = chk.table("volume", data.get("volume", {}), Volume)
    _positive(chk, "volume", volume, ("radius",))
    if volume.z_max <= volume.z_min:
        chk.fail("volume", "z_max", f"{volume.z_max} must be > z_min ({volume.z_min})")
    sweep = chk.table("sweep", data.get("sweep", {}), Sweep)
    _positive(chk, "sweep", sweep, ("z_step",))
    if sweep.z_top < sweep.z_bottom:
        chk.fail("sweep", "z_top", f"{sweep.z_top} must be >= z_bottom ({sweep.z_bottom})")
    if not (sweep.z_top - sweep.z_bottom) / sweep.z_step <= 1e6:
        chk.fail("sweep", "z_step", f"{sweep.z_step} gives more than a million profiles over "
                 f"{sweep.z_top - sweep.z_bottom:g} m")
    physics = chk.table("physics", data.get("physics", {}), Physics)
    _unit(chk, "physics", physics, ("dropout_base", "mixed_pixel_prob", "outlier_rate"))
    _positive(chk, "physics", physics, ("mixed_pixel_jump",))
    if not (0 <= physics.dropout_start_deg < physics.dropout_end_deg <= 90):
        chk.fail("physics", "dropout_end_deg", "need 0 <= dropout_start_deg < dropout_end_deg <= 90")
    noise = chk.table("noise", data.get("noise", {}), Noise)
    if noise.model not in _NOISE_MODELS:
        chk.fail("noise", "model", f"{noise.model!r} (allowed: {', '.join(_NOISE_MODELS)})")
    _positive(chk, "noise", noise, ("range_sigma", "quantization_step"), allow_zero=True)
    _positive(chk, "noise", noise, ("reference_range", "baseline"))
    if noise.subpixel <= 0:
        chk.fail("noise", "subpixel", f"{noise.subpixel} must be a positive integer")

    heads_raw = data.get("head", [])
    if not isinstance(heads_raw, list) or not heads_raw:
        chk.fail("", "head", "at least one [[head]] table is required")
    heads: list[StripeHead | CameraHead] = []
    for i, h in enumerate(heads_raw):
        where = f"head[{i}]"
        if not isinstance(h, dict):
            chk.fail("", where, "expected a table")
        kind = h.get("kind")
        if kind not in _HEAD_KINDS:
            chk.fail(where, "kind", f"{kind!r} (allowed: {', '.join(_HEAD_KINDS)})")
        body = {k: v for k, v in h.items() if k != "kind"}
        if kind == "stripe":
            head = chk.table(where, body, StripeHead, required=("name", "position"))
            if head.samples <= 0:
                chk.fail(where, "samples", f"{head.samples} must be a positive integer")
            _positive(chk, where, head, ("stripe_width", "near", "far"))
            if not (0.0 < head.triangulation_angle_deg < 80.0):
                chk.fail(where, "triangulation_angle_deg", f"{head.triangulation_angle_deg} must be in (0, 80)")
            if head.standoff <= 0:
                chk.fail(where, "look_at", "must differ from position")
        else:
            head = chk.table(where, body, CameraHead, required=("name", "position", "look_at"))
            for k in ("width", "height"):
                if getattr(head, k) <= 0:
                    chk.fail(where, k, f"{getattr(head, k)} must be a positive integer")
            _positive(chk, where, head, ("fx", "fy", "near", "far"))
            if math.dist(head.position, head.look_at) == 0:
                chk.fail(where, "look_at", "must differ from position")
        if head.far <= head.near:
            chk.fail(where, "far", f"{head.far} must be > near ({head.near})")
        if any(o.name == head.name for o in heads):
            chk.fail(where, "name", f"duplicate head name {head.name!r}")
        heads.append(head)
    if len(heads) > 255:
        chk.fail("", "head", "at most 255 heads")

    occ_raw = data.get("occluder", [])
    if not isinstance(occ_raw, list):
        chk.fail("", "occluder", "must be an array of tables [[occluder]]")
    occluders = []
    for i, o in enumerate(occ_raw):
        where = f"occluder[{i}]"
        occ = chk.table(where, o, Occluder, required=("kind", "center"))
        if occ.kind not in _OCCLUDER_KINDS:
            chk.fail(where, "kind", f"{occ.kind!r} (allowed: {', '.join(_OCCLUDER_KINDS)})")
        _positive(chk, where, occ, ("radius", "height"))
        if min(occ.size) <= 0:
            chk.fail(where, "size", f"{list(occ.size)} must be three numbers > 0")
        occluders.append(occ)
    rig = Rig(name=name, description=desc, volume=volume, sweep=sweep, heads=tuple(heads),
              physics=physics, noise=noise, occluders=tuple(occluders), source=source)
    from scape_core.validate import check_memory

    check_memory(f"{source}: head", rig.n_rays * BYTES_PER_RAY, f"{rig.n_rays} rays a scan")
    return rig


def rig_from_toml(text: str, source: str = "<rig>") -> Rig:
    """A rig from the text of a rig TOML file, with the validation :func:`load_rig` applies
    (RigError naming ``source`` and the key). A sweep sends a custom rig this way, as content,
    to machines that cannot read the file."""
    import tomllib

    if not isinstance(text, str):
        raise RigError(f"{source}: rig TOML must be text, got {type(text).__name__}")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: not valid TOML ({exc})") from None
    except (ValueError, RecursionError) as exc:  # an integer of more digits than Python converts
        raise RigError(f"{source}: not valid TOML ({str(exc)[:80] or 'nested too deeply'})") from None
    return rig_from_dict(data, source=source)


def list_rigs() -> list[str]:
    """Names of the rigs shipped with the package (``scape_sim/rigs/``)."""
    return sorted(p.stem for p in RIGS_DIR.glob("*.toml"))


def load_rig(name_or_path: str | Path) -> Rig:
    """A rig by name (``scape_sim/rigs/NAME.toml``, see :func:`list_rigs`) or by path to a TOML file."""
    p = Path(name_or_path)
    if not p.suffix and str(name_or_path) in list_rigs():      # a name means the shipped rig, whatever lies in cwd
        p = RIGS_DIR / f"{name_or_path}.toml"
    elif not p.suffix and not p.exists():
        p = RIGS_DIR / f"{name_or_path}.toml"
        if not p.exists():
            raise RigError(f"unknown rig {str(name_or_path)!r} (allowed: {', '.join(list_rigs())} or a .toml path)")
    if not p.exists():
        raise RigError(f"{p}: rig file not found")
    from scape_core.validate import read_toml

    if not str(name_or_path).strip():
        raise RigError(f"rig {str(name_or_path)!r}: expected a rig name ({', '.join(list_rigs())}) or a .toml path")
    try:
        data = read_toml(p, "rig file (TOML)")
    except InputError as exc:
        raise RigError(str(exc)) from None
    return rig_from_dict(data, source=str(p))

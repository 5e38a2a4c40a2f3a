"""People drawn from a real adult population: stature and body-mass index from a public survey.

The body data set and the check sets draw their adults here. Each person's sex, age (years),
stature (m) and body-mass index (kg/m^2) are drawn first, from the adult population of
:data:`SURVEY` (NHANES 2015-2018, both sexes, age uniform in 18-80 years); then the anny
phenotype that has that stature and that BMI is found by a search over anny's height and build
axes (:func:`solve_phenotypes`), the other phenotype values and a few local shape changes drawn
at random. The BMI of a mesh is its volume's mass at 1,000 kg/m^3 over the square of its
stature (the rest pose's vertical extent), as for the survey's people the scale's mass over the
square of their measured height.

What the body model allows bounds what can be hit: statures of 1.45-2.00 m and BMIs of 17-40
are drawn (the survey's distribution truncated there); a target anny cannot reach is met as
closely as it can be, and what was reached is recorded, never the target.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from scape_core.errors import InputError

#: the truncation of the drawn population (anny reaches these; the survey's tails go beyond)
HEIGHT_RANGE_M = (1.45, 2.00)
BMI_RANGE = (17.0, 40.0)
AGE_RANGE_YEARS = (18.0, 80.0)
#: tissue density for the volume BMI (kg/m^3)
DENSITY = 1000.0


@dataclass(frozen=True)
class Survey:
    """Published percentiles of stature (cm) and BMI (kg/m^2) per sex."""

    name: str
    percentiles: tuple[float, ...]
    height_cm: dict[str, tuple[float, ...]]
    bmi: dict[str, tuple[float, ...]]


#: US adults aged 20 and over, NHANES 2015-2018: Fryar C.D., Carroll M.D., Gu Q., Afful J.,
#: Ogden C.L., "Anthropometric reference data for children and adults: United States, 2015-2018",
#: National Center for Health Statistics, Vital Health Stat 3(46), 2021 (tables of height and
#: BMI for adults aged 20 and over, all races, by sex; rounded to 0.1).
SURVEY = Survey(
    name="NHANES 2015-2018, adults 20 and over (Fryar et al. 2021, Vital Health Stat 3(46))",
    percentiles=(5, 10, 15, 25, 50, 75, 85, 90, 95),
    height_cm={"male": (163.0, 165.7, 167.5, 170.5, 175.5, 180.5, 183.3, 185.1, 187.9),
               "female": (150.3, 152.8, 154.5, 157.2, 161.8, 166.4, 168.9, 170.6, 173.2)},
    bmi={"male": (21.0, 22.4, 23.4, 25.1, 28.3, 32.3, 34.9, 36.9, 40.3),
         "female": (19.9, 21.2, 22.3, 24.1, 28.4, 33.7, 36.9, 39.2, 43.1)},
)

#: local changes that add fat where people carry it, used past anny's weight axis (the heaviest
#: builds): each scaled by the build parameter's last segment (:func:`build_phenotype`)
FAT_CHANGES: dict[str, float] = {
    "stomach-pregnant-incr": 0.6, "measure-waist-circ-incr": 1.0, "measure-hips-circ-incr": 0.8,
    "buttocks-volume-incr": 0.6, "torso-scale-depth-incr": 0.6, "measure-thigh-circ-incr": 0.8,
    "l-upperleg-fat-incr": 0.8, "r-upperleg-fat-incr": 0.8, "l-upperarm-fat-incr": 0.8,
    "r-upperarm-fat-incr": 0.8, "neck-double-incr": 0.6, "measure-bust-circ-incr": 0.5,
}
#: local changes never drawn at random (they are the build's own, or the face's)
_RANDOM_LOCAL_EXCLUDE = tuple(FAT_CHANGES)


@dataclass(frozen=True)
class Person:
    """One drawn adult: the targets, and the anny phenotype found for them."""

    sex: str                   # "male" | "female"
    age_years: float
    target_height_m: float
    target_bmi: float
    phenotype: dict            # the keyword arguments of scape_sim.subjects.Phenotype
    height_m: float            # reached by the phenotype (rest pose)
    bmi: float                 # reached by the phenotype (1,000 kg/m^3)


def _fit_normal(values: tuple[float, ...], percentiles: tuple[float, ...], log: bool = False) -> tuple[float, float]:
    """(mu, sigma) of the normal (of log values with ``log``) closest to the percentiles."""
    from scipy.stats import norm

    z = norm.ppf(np.asarray(percentiles, np.float64) / 100.0)
    y = np.log(values) if log else np.asarray(values, np.float64)
    A = np.stack([np.ones_like(z), z], axis=1)
    mu, sigma = np.linalg.lstsq(A, y, rcond=None)[0]
    return float(mu), float(sigma)


def _truncated_ppf(u: np.ndarray, mu: float, sigma: float, lo: float, hi: float, log: bool) -> np.ndarray:
    """Values of the (log-)normal truncated to [lo, hi] at the quantiles ``u`` in [0, 1)."""
    from scipy.stats import norm

    a, b = (np.log([lo, hi]) if log else np.array([lo, hi]))
    ca, cb = norm.cdf((a - mu) / sigma), norm.cdf((b - mu) / sigma)
    x = mu + sigma * norm.ppf(ca + np.asarray(u) * (cb - ca))
    return np.exp(x) if log else x


def draw_targets(n: int, rng: np.random.Generator, survey: Survey = SURVEY) -> list[dict]:
    """``n`` adults alternating male/female: sex, age (years, uniform in :data:`AGE_RANGE_YEARS`),
    stature (m; normal fitted to the survey's percentiles) and BMI (log-normal fitted likewise),
    truncated to :data:`HEIGHT_RANGE_M` and :data:`BMI_RANGE`; stature and BMI drawn independently.
    Three uniforms a person, in order: more people keep the first ones."""
    if n < 0:
        raise InputError(f"number of people must be >= 0, got {n}")
    u = rng.uniform(size=(n, 3))
    sexes = np.array(["female" if i % 2 else "male" for i in range(n)])
    age = AGE_RANGE_YEARS[0] + u[:, 0] * (AGE_RANGE_YEARS[1] - AGE_RANGE_YEARS[0])
    height, bmi = np.empty(n), np.empty(n)
    for sex in ("male", "female"):
        k = sexes == sex
        hm, hs = _fit_normal(tuple(h / 100.0 for h in survey.height_cm[sex]), survey.percentiles)
        bm, bs = _fit_normal(survey.bmi[sex], survey.percentiles, log=True)
        height[k] = _truncated_ppf(u[k, 1], hm, hs, *HEIGHT_RANGE_M, log=False)
        bmi[k] = _truncated_ppf(u[k, 2], bm, bs, *BMI_RANGE, log=True)
    return [{"sex": str(sexes[i]), "age_years": float(age[i]), "height_m": float(height[i]), "bmi": float(bmi[i])}
            for i in range(n)]


@functools.lru_cache(maxsize=1)
def _age_mapping():
    """anny's own calibrated map from years to its age axis (WHO stature-for-age)."""
    import torch
    from anny.paths import get_anny_root_dir
    from anny.shape_distribution import MorphologicalAgeMapping

    state = torch.load(get_anny_root_dir() / "data" / "shape_calibration" / "boys.pth", weights_only=True,
                       map_location="cpu")
    mapping = MorphologicalAgeMapping()
    mapping.load_state_dict(state["morphological_age_mapping"])
    return mapping


def anny_age(years: np.ndarray | float) -> np.ndarray:
    """anny's age parameter for ages in years (its calibrated morphological-age map)."""
    import torch

    y = torch.as_tensor(np.atleast_1d(np.asarray(years, np.float64)), dtype=torch.float64)
    with torch.no_grad():
        return np.clip(_age_mapping().morphological_to_anny_age(y).numpy(), 0.0, 1.0)


#: the build axis: s in [0, 4] walks anny's (muscle, weight) plane from its thinnest corner to its
#: heaviest, then adds :data:`FAT_CHANGES` (see build_phenotype)
BUILD_RANGE = (0.0, 4.0)


def build_values(s: np.ndarray, muscle0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(muscle, weight, fat) along the build axis ``s`` (n,) for a person of muscle ``muscle0``:
    [0, 1] muscle 0 -> muscle0 at the lowest weight; [1, 2] weight 0 -> 1 at muscle0; [2, 3] muscle
    muscle0 -> 0 at the highest weight; [3, 4] the fat changes 0 -> 1 on top."""
    s = np.asarray(s, np.float64)
    m0 = np.broadcast_to(np.asarray(muscle0, np.float64), s.shape)
    muscle = np.where(s < 1, m0 * s, np.where(s < 2, m0, m0 * np.clip(3 - s, 0, 1)))
    weight = np.clip(s - 1, 0, 1)
    fat = np.clip(s - 3, 0, 1)
    return muscle, weight, fat


class _Meter:
    """Stature and volume BMI of many anny phenotypes at once (rest pose, one torch batch)."""

    def __init__(self, model) -> None:
        self.model = model
        self.faces = self.model.faces
        self.labels = list(self.model.local_change_labels)
        self._fat = np.zeros(len(self.labels))
        for k, v in FAT_CHANGES.items():
            self._fat[self.labels.index(k)] = v

    def measure(self, pheno: np.ndarray, local: np.ndarray, fat: np.ndarray,
                bmi: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """pheno (n, 6) in PHENOTYPE_NAMES order, local (n, L) random local changes, fat (n,) in
        [0, 1] -> (stature m (n,), BMI (n,); NaN without ``bmi``, which skips the volume)."""
        import torch

        anny_model = self.model._model
        lc = np.clip(local + fat[:, None] * self._fat[None], -1.0, 1.0)
        if not hasattr(self, "_faces_t"):
            self._faces_t = torch.as_tensor(self.faces.astype(np.int64))
        F = self._faces_t
        heights, bmis = [], []
        for i in range(0, len(pheno), 64):
            ph = torch.as_tensor(pheno[i:i + 64], dtype=torch.float64)
            lct = torch.as_tensor(lc[i:i + 64], dtype=torch.float64)
            with torch.no_grad():
                coeffs = anny_model._get_phenotype_blendshape_coefficients(ph, lct, torch.zeros((len(ph), 0),
                                                                                                 dtype=torch.float64))
                V = anny_model.get_rest_vertices(coeffs)
                H = (V[:, :, 2].amax(1) - V[:, :, 2].amin(1)).numpy()
                if bmi:
                    vol = (torch.cross(V[:, F[:, 0]], V[:, F[:, 1]], dim=-1) * V[:, F[:, 2]]).sum(-1).sum(-1).abs() / 6.0
                    bmis.append(DENSITY * vol.numpy() / H**2)
                else:
                    bmis.append(np.full(len(H), np.nan))
            heights.append(H)
        return np.concatenate(heights), np.concatenate(bmis)


def _root_on_grid(x: np.ndarray, y: np.ndarray, target: float, prefer: float) -> float:
    """The x where the piecewise-linear y(x) crosses ``target`` nearest ``prefer``; the x of the
    closest y when it never does."""
    d = y - target
    roots = []
    for i in range(len(x) - 1):
        if d[i] == 0:
            roots.append(x[i])
        elif d[i] * d[i + 1] < 0:
            roots.append(x[i] + (x[i + 1] - x[i]) * d[i] / (d[i] - d[i + 1]))
    if d[-1] == 0:
        roots.append(x[-1])
    if not roots:
        return float(x[np.argmin(np.abs(d))])
    return float(min(roots, key=lambda r: abs(r - prefer)))


_H_COARSE = np.linspace(0.0, 1.0, 5)
_S_COARSE = np.linspace(*BUILD_RANGE, 9)
_FINE = np.linspace(-1.0, 1.0, 3)


def solve_phenotypes(targets: list[dict], rng: np.random.Generator, model, n_local: int = 12,
                     local_scale: float = 0.35, rounds: int = 2) -> list[Person]:
    """The anny phenotype of each target person (:func:`draw_targets`), measured on ``model``
    (:func:`scape_sim.subjects.body_model`).

    Fixed per person: gender (near 0 for men, near 1 for women), age (:func:`anny_age`),
    proportions (uniform 0.2-0.8), a muscle tone (uniform 0.3-0.7) and ``n_local`` random local
    changes uniform in [-local_scale, local_scale] (as the uniform population has). Searched:
    anny's height axis and the build axis (:func:`build_values`), alternately, each on a coarse
    grid then a fine one around its root, evaluated in one batch each, ``rounds`` times; the root nearest the person's muscle tone wins."""
    meter = _Meter(model)
    L = len(meter.labels)
    n = len(targets)
    if n == 0:
        return []
    allowed = [j for j, k in enumerate(meter.labels) if k not in _RANDOM_LOCAL_EXCLUDE]
    gender, age, proportions, muscle0 = (np.empty(n) for _ in range(4))
    local = np.zeros((n, L))
    for i, t in enumerate(targets):         # the per-person draws, in a fixed order
        gender[i] = rng.uniform(0.85, 1.0) if t["sex"] == "female" else rng.uniform(0.0, 0.15)
        proportions[i] = rng.uniform(0.2, 0.8)
        muscle0[i] = rng.uniform(0.3, 0.7)
        picks = np.sort(rng.choice(allowed, size=min(n_local, len(allowed)), replace=False))
        local[i, picks] = rng.uniform(-local_scale, local_scale, size=len(picks))
    age[:] = anny_age([t["age_years"] for t in targets])
    target_h = np.array([t["height_m"] for t in targets])
    target_b = np.array([t["bmi"] for t in targets])
    h, s = np.full(n, 0.5), np.full(n, 1.5)

    def measure(hv: np.ndarray, sv: np.ndarray, bmi: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """hv, sv (n, k) grids per person -> stature, BMI (n, k), all in one batch."""
        k = hv.shape[1]
        m0 = np.repeat(muscle0, k)
        mus, ws, fats = build_values(sv.ravel(), m0)
        P = np.stack([np.repeat(gender, k), np.repeat(age, k), mus, ws, hv.ravel(), np.repeat(proportions, k)], 1)
        H, B = meter.measure(P, np.repeat(local, k, 0), fats, bmi=bmi)
        return H.reshape(n, k), B.reshape(n, k)

    def roots(x: np.ndarray, y: np.ndarray, target: np.ndarray, prefer: np.ndarray, lo: float, hi: float):
        return np.array([np.clip(_root_on_grid(x[i], y[i], target[i], prefer[i]), lo, hi) for i in range(n)])

    for _ in range(rounds):
        # stature is near linear in h: a coarse grid, then a fine one around the root; the same for s
        hg = np.broadcast_to(_H_COARSE, (n, len(_H_COARSE)))
        h = roots(hg, measure(hg, np.repeat(s[:, None], hg.shape[1], 1), bmi=False)[0], target_h, h, 0.0, 1.0)
        hg = np.clip(h[:, None] + 0.1 * _FINE[None], 0.0, 1.0)
        h = roots(hg, measure(hg, np.repeat(s[:, None], hg.shape[1], 1), bmi=False)[0], target_h, h, 0.0, 1.0)
        sg = np.broadcast_to(_S_COARSE, (n, len(_S_COARSE)))
        s = roots(sg, measure(np.repeat(h[:, None], sg.shape[1], 1), sg)[1], target_b, np.full(n, 1.5), *BUILD_RANGE)
        sg = np.clip(s[:, None] + 0.25 * _FINE[None], *BUILD_RANGE)
        s = roots(sg, measure(np.repeat(h[:, None], sg.shape[1], 1), sg)[1], target_b, s, *BUILD_RANGE)
    H, B = measure(h[:, None], s[:, None])
    mus, ws, fats = build_values(s, muscle0)
    people = []
    for i, t in enumerate(targets):
        changes = {meter.labels[j]: float(local[i, j]) for j in np.flatnonzero(local[i])}
        if fats[i] > 0:
            for key, v in FAT_CHANGES.items():
                changes[key] = float(np.clip(changes.get(key, 0.0) + fats[i] * v, -1.0, 1.0))
        ph = dict(gender=float(gender[i]), age=float(age[i]), muscle=float(mus[i]), weight=float(ws[i]),
                  height=float(h[i]), proportions=float(proportions[i]), local_changes=dict(sorted(changes.items())))
        people.append(Person(sex=t["sex"], age_years=float(t["age_years"]), target_height_m=float(t["height_m"]),
                             target_bmi=float(t["bmi"]), phenotype=ph, height_m=float(H[i, 0]), bmi=float(B[i, 0])))
    return people


def sample_population(n: int, rng: np.random.Generator, model, survey: Survey = SURVEY) -> list[Person]:
    """``n`` adults of the survey's population (:func:`draw_targets`, :func:`solve_phenotypes` on
    ``model``), from two streams of ``rng``: more people keep the first ones."""
    target_rng, solve_rng = (np.random.default_rng(s) for s in rng.integers(0, 2**63, size=2))
    return solve_phenotypes(draw_targets(n, target_rng, survey), solve_rng, model)


def measure_people(model, phenotypes: list) -> tuple[np.ndarray, np.ndarray]:
    """(stature m, volume BMI) of anny phenotypes (:class:`scape_sim.subjects.Phenotype`, rest
    pose) on ``model``, as the population is solved for."""
    meter = _Meter(model)
    P = np.stack([ph.values() for ph in phenotypes])
    local = np.zeros((len(phenotypes), len(meter.labels)))
    for i, ph in enumerate(phenotypes):
        for k, v in ph.local_changes.items():
            local[i, meter.labels.index(k)] = v
    return meter.measure(P, local, np.zeros(len(phenotypes)))


def percentile_table(heights_m: np.ndarray, bmis: np.ndarray, sexes: list[str],
                     survey: Survey = SURVEY) -> list[dict]:
    """Rows (quantity, sex, percentile, generated, survey) comparing a generated set's stature (cm)
    and BMI percentiles with the survey's."""
    rows = []
    sexes_arr = np.asarray(sexes)
    for qty, values, ref in (("stature_cm", 100.0 * np.asarray(heights_m), survey.height_cm),
                             ("bmi", np.asarray(bmis), survey.bmi)):
        for sex in ("male", "female"):
            v = values[sexes_arr == sex]
            for p, r in zip(survey.percentiles, ref[sex]):
                rows.append({"quantity": qty, "sex": sex, "percentile": p,
                             "generated": float(np.percentile(v, p)) if len(v) else float("nan"),
                             "survey": float(r), "n": int(len(v))})
    return rows

"""The survey population: targets drawn as the survey's percentiles say, phenotypes that hit them."""

from __future__ import annotations

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_sim import population as pop


def test_targets_follow_the_survey_percentiles_within_the_truncation():
    t = pop.draw_targets(4000, np.random.default_rng(0))
    assert [x["sex"] for x in t[:4]] == ["male", "female", "male", "female"]
    for sex in ("male", "female"):
        h = np.array([x["height_m"] for x in t if x["sex"] == sex]) * 100
        b = np.array([x["bmi"] for x in t if x["sex"] == sex])
        assert pop.HEIGHT_RANGE_M[0] * 100 <= h.min() and h.max() <= pop.HEIGHT_RANGE_M[1] * 100
        assert pop.BMI_RANGE[0] <= b.min() and b.max() <= pop.BMI_RANGE[1]
        # the interior percentiles match the survey's; cutting BMI at 40 (about a tenth of the
        # survey's women are above it) pulls the upper BMI percentiles down, never up
        for p, ref_h, ref_b in zip(pop.SURVEY.percentiles, pop.SURVEY.height_cm[sex], pop.SURVEY.bmi[sex]):
            if 15 <= p <= 75:
                assert abs(np.percentile(h, p) - ref_h) < 1.5, (sex, p)
            if 10 <= p <= 25:
                assert abs(np.percentile(b, p) - ref_b) < 1.2, (sex, p)
            if p >= 50:
                assert np.percentile(b, p) < ref_b + 1.0, (sex, p)
    ages = np.array([x["age_years"] for x in t])
    assert ages.min() >= 18 and ages.max() <= 80


def test_targets_are_seeded():
    a = pop.draw_targets(5, np.random.default_rng(3))
    b = pop.draw_targets(5, np.random.default_rng(3))
    assert a == b
    with pytest.raises(InputError, match="number of people"):
        pop.draw_targets(-1, np.random.default_rng(0))


def test_solved_phenotypes_reach_their_stature_and_bmi_and_stay_in_range():
    targets = [{"sex": "female", "age_years": 45.0, "height_m": 1.62, "bmi": 36.0},
               {"sex": "male", "age_years": 70.0, "height_m": 1.88, "bmi": 19.0}]
    from scape_sim.subjects import Phenotype, body_model

    people = pop.solve_phenotypes(targets, np.random.default_rng(1), body_model())
    for p, t in zip(people, targets):
        assert abs(p.height_m - t["height_m"]) < 0.002
        assert abs(p.bmi - t["bmi"]) < 0.3
        vals = Phenotype(**p.phenotype).values()
        assert ((0 <= vals) & (vals <= 1)).all()
        assert all(-1 <= v <= 1 for v in p.phenotype["local_changes"].values())
    assert people[0].phenotype["gender"] > 0.8 and people[1].phenotype["gender"] < 0.2
    # what is recorded is what the body model gives for the phenotype (a second, independent measurement)
    V = body_model().rest_shape(Phenotype(**people[0].phenotype)).vertices
    assert abs(np.ptp(V[:, 2]) - people[0].height_m) < 1e-9
    H, B = pop.measure_people(body_model(), [Phenotype(**p.phenotype) for p in people])
    assert np.allclose(B, [p.bmi for p in people])


def test_anny_age_is_monotone_in_years():
    a = pop.anny_age([18, 30, 50, 80])
    assert (np.diff(a) > 0).all() and 0.6 < a[0] < a[-1] <= 1.0


def test_an_unknown_population_is_refused_naming_the_field(tmp_path):
    from scape_sim.subjects import generate_datasets

    with pytest.raises(InputError, match="population: expected one of survey, uniform"):
        generate_datasets(tmp_path / "d", n_poses=1, n_bodies=1, population="tall")


def test_percentile_table_pairs_generated_and_survey_values():
    rows = pop.percentile_table(np.array([1.7, 1.8, 1.6, 1.65]), np.array([22.0, 30.0, 25.0, 28.0]),
                                ["male", "male", "female", "female"])
    r = [x for x in rows if x["quantity"] == "stature_cm" and x["sex"] == "male" and x["percentile"] == 50][0]
    assert r["generated"] == pytest.approx(175.0) and r["survey"] == pop.SURVEY.height_cm["male"][4]

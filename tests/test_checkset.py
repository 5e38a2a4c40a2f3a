"""Dev and sealed check sets, and a depth camera placed as a person would set it up."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_sim import checkset as cs
from scape_sim.scanner import load_rig
from scape_sim.scanner.rig import RigError


def test_the_check_split_is_sealed_to_its_seed():
    assert cs.split_seed("check", None) == cs.CHECK_SEED
    assert cs.split_seed("check", cs.CHECK_SEED) == cs.CHECK_SEED
    with pytest.raises(InputError, match="sealed"):
        cs.split_seed("check", 5)
    assert cs.split_seed("dev", None) == cs.DEV_SEED and cs.split_seed("dev", 7) == 7
    assert cs.DEV_SEED != cs.CHECK_SEED
    with pytest.raises(InputError, match="split: expected one of dev, check"):
        cs.split_seed("test", None)


def test_camera_placement_moves_the_camera_and_aims_it():
    rig = load_rig("kinect_v1_front")
    placed = rig.with_camera_placement(3.0, 1.4, 0.9, lateral=0.1)
    (h,) = placed.heads
    # the subject 0.1 m to the camera's right: the camera (at -y, looking +y, its right +x) slides to -x
    assert h.position == pytest.approx((-0.1, -3.0, 1.4))
    assert h.look_at == pytest.approx((-0.1, 0.0, 0.9))
    assert rig.heads[0].position != h.position            # the rig itself is unchanged
    with pytest.raises(RigError, match="camera placement distance = -1.0: expected metres"):
        rig.with_camera_placement(-1.0, 1.0, 1.0)
    with pytest.raises(RigError, match="stripe heads only"):
        load_rig("cyberware_wbx").with_camera_placement(2.0, 1.0, 1.0)


def test_draws_are_seeded_prefix_stable_and_kinds_differ():
    a = cs.draw_cases("hard", 2, 11)
    b = cs.draw_cases("hard", 3, 11)
    for x, y in zip(a, b):
        assert x["pose_name"] == y["pose_name"] and x["heading_deg"] == y["heading_deg"]
        assert x["placement"] == pytest.approx(y["placement"]) and x["person"].bmi == pytest.approx(y["person"].bmi)
    assert all(c["pose_name"].endswith("~") and c["pose_name"] != "scan_stance~" for c in b)
    p = cs.draw_cases("population", 2, 11)
    assert all(c["pose_name"] == "scan_stance~" for c in p)
    assert all(min(c["heading_deg"], 360 - c["heading_deg"]) <= cs.WORLD.population_heading_deg + 1e-9 for c in p)
    for c in b:
        pl = c["placement"]
        assert cs.WORLD.camera_distance_m[0] <= pl["distance"] <= cs.WORLD.camera_distance_m[1]
        assert abs(pl["lateral"]) <= cs.WORLD.lateral_m
    with pytest.raises(InputError, match="kind: expected one of hard, population"):
        cs.draw_cases("easy", 2, 1)


def test_a_generated_set_loads_and_scans_from_its_placed_camera(tmp_path):
    from scape_sim.scanner import scan_mesh

    m = cs.generate_check_set(tmp_path / "set", kind="hard", split="dev", n=1, seed=3)
    assert m["split"] == "dev" and not m["sealed"] and m["seed"] == 3
    manifest, cases = cs.load_check_set(tmp_path / "set")
    assert json.loads((tmp_path / "set" / "manifest.json").read_text())["cases"][0]["name"] == "case_00"
    (case,) = cases
    assert case.vertices.shape == (13348, 3) and case.person["sex"] == "male"
    assert abs(np.ptp(case.vertices[:, 2]) - 0) > 0.5
    rig = cs.placed_rig(load_rig("kinect_v1_front"), case)
    cam = np.array(rig.heads[0].position)
    assert math.hypot(cam[0], cam[1]) == pytest.approx(math.hypot(case.placement["distance"], case.placement["lateral"]))
    scan, _ = scan_mesh(case.vertices, case.faces, rig, seed=0, compute_coverage=False)
    assert scan.n_points > 2000
    assert cs.placed_rig(load_rig("cyberware_wbx"), case) == load_rig("cyberware_wbx")


def test_a_folder_that_is_not_a_set_is_refused_naming_the_file(tmp_path):
    with pytest.raises(InputError, match="manifest.json: no manifest.json: not a check set"):
        cs.load_check_set(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"generator": "other"}))
    with pytest.raises(InputError, match="field 'generator'"):
        cs.load_check_set(tmp_path)


def test_the_cli_refuses_a_seed_for_the_sealed_split(tmp_path):
    from typer.testing import CliRunner

    from scape_sim.cli import app

    r = CliRunner().invoke(app, ["checkset", "--out", str(tmp_path / "x"), "--split", "check", "--seed", "5"])
    assert r.exit_code == 2 and "sealed" in r.output


def test_the_benchmark_counts_unflagged_failures_and_needless_flags():
    from benchmarks.bench_checkset import summarise

    def row(split, mean, flag):
        return {"set": split, "rig": "kinect", "mean_mm": mean, "surface_mm": mean / 2, "low_confidence": flag,
                "seconds": 1.0}

    rows = [row("check", 80.0, False), row("check", 60.0, True), row("check", 10.0, True), row("check", 15.0, False),
            row("dev", 5.0, False)]
    s = summarise(rows, with_poisson=False)
    c = s["check/kinect"]
    assert (c["cases"], c["over_50"], c["over_50_unflagged"], c["flagged"], c["flagged_under_20"]) == (4, 2, 1, 2, 1)
    assert c["median_case_mm"] == pytest.approx(37.5) and c["mean_of_means_mm"] == pytest.approx(41.25)
    assert list(s) == ["dev/kinect", "check/kinect"]          # dev beside check

"""The model's own error floor (scape_sim.evaluate.capacity): behaviour, not benchmark figures."""

from __future__ import annotations

import numpy as np

from scape_core.model.skeleton import part_motions
from scape_sim.evaluate.capacity import capacity_case
from tests.test_shape_model import small_models


def test_floor_is_small_for_a_mesh_the_model_represents_and_larger_for_a_person_it_never_saw():
    sm = small_models()
    model = sm["model"]
    R, _ = part_motions(model.template_vertices, sm["poses"][3], model.faces, model.face_parts, model.n_parts)
    V = model.synthesize(R, np.array([1.0, -0.6, 0.4]), translation=np.array([0.1, -0.05, 1.0]))
    inside = capacity_case(model, V, model.faces, model.face_parts)
    assert inside["synthesis"]["mean_mm"] < 2.0, inside
    assert inside["perfect_scan_mean_mm"] is not None and inside["perfect_scan_mean_mm"] < 3.0, inside
    # the 5th person was held out of the 3-component shape space: the model cannot represent them
    held = capacity_case(model, sm["bodies"][4], model.faces, model.face_parts, perfect_scan=False)
    assert held["perfect_scan_mean_mm"] is None
    assert held["synthesis"]["mean_mm"] > max(1.0, 2 * inside["synthesis"]["mean_mm"]), (inside, held)
    assert held["part_rigid_residual_mean_mm"] <= held["synthesis"]["mean_mm"]
    assert len(held["synthesis"]["per_part_mean_mm"]) == model.n_parts

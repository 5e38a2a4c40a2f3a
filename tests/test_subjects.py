"""Ground-truth people: determinism, mesh validity, segmentation, limits, tissue."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest
import trimesh

from scape_core.errors import InputError
from scape_core.io.mesh import load_mesh
from scape_sim import poses as P
from scape_sim.subjects import (PARTS, DatasetTruth, Phenotype, POSE_SUBJECT, body_model, generate_datasets,
                                validate_phenotype)


def test_same_seed_gives_byte_identical_files(small_dataset, tmp_path):
    first, _ = small_dataset
    second = tmp_path / "again"
    generate_datasets(second, n_poses=4, n_bodies=2, seed=3)
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(files) == 4 + 2 + 2 + 1
    for rel in files:
        assert filecmp.cmp(first / rel, second / rel, shallow=False), rel


def test_different_seed_gives_different_people(small_dataset, tmp_path):
    first, _ = small_dataset
    other = tmp_path / "other"
    generate_datasets(other, n_poses=1, n_bodies=1, seed=4)
    a, _ = load_mesh(first / "body" / "body_000.ply")
    b, _ = load_mesh(other / "body" / "body_000.ply")
    assert np.abs(a - b).max() > 0.01


def test_meshes_are_watertight_manifold_bodies_on_the_floor(small_dataset):
    out, manifest = small_dataset
    for rel in manifest["pose"]["meshes"] + manifest["body"]["meshes"]:
        V, F = load_mesh(out / rel)
        assert V.shape == (13348, 3) and F.shape == (26692, 3)
        tm = trimesh.Trimesh(V, F, process=False)
        assert tm.is_watertight and tm.is_winding_consistent, rel
        assert tm.volume > 0.03, rel  # outward normals, a body-sized volume (m^3)
        assert abs(V[:, 2].min()) < 1e-9  # standing on the floor
        assert 1.3 < V[:, 2].max() < 2.4, rel  # a human height, arms possibly raised


def test_segmentation_covers_every_triangle_and_parts_are_connected():
    model = body_model()
    parts = model.face_parts
    assert parts.shape == (len(model.faces),)
    assert set(np.unique(parts)) == set(range(len(PARTS)))
    adj = trimesh.graph.face_adjacency(model.faces)
    for k in range(len(PARTS)):
        sel = np.flatnonzero(parts == k)
        mask = (parts[adj[:, 0]] == k) & (parts[adj[:, 1]] == k)
        comps = trimesh.graph.connected_components(adj[mask], nodes=sel, min_len=1)
        assert len(comps) == 1, (PARTS[k], [len(c) for c in comps])


def test_truth_is_saved_apart_and_consistent(small_dataset):
    out, _ = small_dataset
    truth = DatasetTruth.load(out / "truth" / "pose.npz")
    assert truth.part_rotations.shape == (4, 16, 3, 3)
    R = truth.part_rotations
    assert np.allclose(np.einsum("nkij,nkil->nkjl", R, R), np.eye(3), atol=1e-9)
    V, _ = load_mesh(out / "pose" / "pose_000.ply")
    lm = truth.landmarks(V)
    assert lm["top_of_head"][2] == pytest.approx(V[:, 2].max(), abs=0.02)
    assert lm["ankle_l"][0] > 0 > lm["ankle_r"][0]  # the subject's left is +x
    assert lm["navel"][1] < 0  # the subject faces -y
    assert len(set(truth.landmark_vertices.tolist())) == len(truth.landmark_vertices)


def test_library_and_sampled_poses_respect_joint_limits():
    for name, pose in P.POSE_LIBRARY.items():
        P.validate_pose(pose, where=name)
    poses = P.sample_poses(70, np.random.default_rng(0))
    assert len(poses) == 70 and poses[0][0] == "scan_stance"
    lo = np.array([j.lower for j in P.JOINTS])
    hi = np.array([j.upper for j in P.JOINTS])
    for name, pose in poses:
        a = P.pose_to_array(pose)
        assert np.all(a >= lo - 1e-9) and np.all(a <= hi + 1e-9), name
    sampled = np.stack([P.pose_to_array(p) for n, p in poses if n.startswith("random")])
    assert sampled.std(axis=0).max() > 10  # real variety, not one pose repeated


def test_tissue_zero_is_plain_dual_quaternion_skinning_by_anny_itself():
    import torch

    model = body_model()
    rest = model.rest_shape(Phenotype(**POSE_SUBJECT))
    pose = P.named_pose("flexing")
    ours = model.pose(rest, pose, tissue=0.0)
    # anny's own forward pass, DQS, driven by the same world bone poses
    T = ours.bone_transforms.copy()
    T[:, :3, 3] -= ours.translation
    anny_model = model._model
    ph = torch.tensor(rest.phenotype.values()[None], dtype=torch.float64)
    lc = torch.zeros((1, len(model.local_change_labels)), dtype=torch.float64)
    with torch.no_grad():
        coeffs = anny_model._get_phenotype_blendshape_coefficients(ph, lc, torch.zeros((1, 0), dtype=torch.float64))
        rest_poses = anny_model.get_rest_model(coeffs)["rest_bone_poses"][0].numpy()
        W = torch.from_numpy((T @ rest_poses)[None])
        out = anny_model(pose_parameters=W, phenotype_kwargs=ph, local_changes_kwargs=lc, pose_parameterization="world")
    ref = out["vertices"][0].numpy() + ours.translation
    assert np.abs(ref - ours.vertices).max() < 1e-9
    flexed = model.pose(rest, pose, tissue=1.0)
    moved = np.linalg.norm(flexed.vertices - ours.vertices, axis=1)
    assert 0.005 < moved.max() < 0.03  # bulges of the order of a centimetre
    # in the rest pose no effect is active
    still = model.pose(rest, {}, tissue=1.0).vertices - model.pose(rest, {}, tissue=0.0).vertices
    assert np.abs(still).max() < 1e-12


def test_bad_phenotype_and_pose_inputs_name_the_field():
    model = body_model()
    with pytest.raises(InputError, match=r"weight=1\.5 is outside its range \[0\.0, 1\.0\]"):
        validate_phenotype(Phenotype(weight=1.5))
    with pytest.raises(InputError, match="unknown local change 'nose-size'"):
        validate_phenotype(Phenotype(local_changes={"nose-size": 0.1}), model.local_change_labels)
    with pytest.raises(InputError, match="unknown pose 'moonwalk'; allowed: .*arms_raised"):
        P.named_pose("moonwalk")
    with pytest.raises(InputError, match="unknown joint 'tail'; allowed: spine_lower"):
        P.validate_pose({"tail": (0, 0, 0)})
    with pytest.raises(InputError, match=r"'knee_l' flex=170 deg is outside its limits \[0, 140\]"):
        P.validate_pose({"knee_l": (170, 0, 0)})
    with pytest.raises(InputError, match="unknown bone 'wing.L'"):
        model.bone("wing.L")
    with pytest.raises(InputError, match="--poses: expected an integer from 1 to 1000"):
        generate_datasets("/nonexistent-never-written", n_poses=0)

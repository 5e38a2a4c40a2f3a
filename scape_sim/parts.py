"""The 16 ground-truth body parts of the anny body model: which bones make each part, and the
segmentation of a mesh into parts (evaluation and the simulated truth; the method recovers its
own parts).
"""

from __future__ import annotations

import numpy as np

#: The 16 ground-truth parts, and the anny bones (side suffix added for _l/_r parts) in each.
PARTS: tuple[str, ...] = (
    "head", "chest", "abdomen", "pelvis",
    "upperarm_l", "forearm_l", "hand_l", "upperarm_r", "forearm_r", "hand_r",
    "thigh_l", "shin_l", "foot_l", "thigh_r", "shin_r", "foot_r",
)
PART_BONE_PREFIXES: dict[str, tuple[str, ...]] = {
    "head": ("neck", "head", "eye"),
    "chest": ("spine02", "spine01", "clavicle", "shoulder01"),
    "abdomen": ("spine04", "spine03"),
    "pelvis": ("root", "spine05", "pelvis"),
    "upperarm": ("upperarm",),
    "forearm": ("lowerarm",),
    "hand": ("wrist", "finger", "metacarpal"),
    "thigh": ("upperleg",),
    "shin": ("lowerleg",),
    "foot": ("foot", "toe"),
}


def vertex_parts(faces: np.ndarray, face_parts: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) part of each vertex: the most common part of its incident triangles (any labelling
    with non-negative integer labels, GT or recovered)."""
    counts = np.zeros((n_vertices, max(len(PARTS), int(np.max(face_parts)) + 1)))
    np.add.at(counts, (faces.ravel(), np.repeat(face_parts, 3)), 1.0)
    return counts.argmax(axis=1)


def bone_part_matrix(bone_labels: list[str]) -> np.ndarray:
    """(J, 16) 0/1 matrix: which part each bone belongs to."""
    M = np.zeros((len(bone_labels), len(PARTS)))
    for j, b in enumerate(bone_labels):
        base, _, side = b.partition(".")
        for group, prefixes in PART_BONE_PREFIXES.items():
            if any(base.startswith(pfx) for pfx in prefixes):
                name = group if group in PARTS else f"{group}_{side.lower()}"
                if name not in PARTS:  # an unsided bone in a sided group: should not happen
                    raise AssertionError(f"bone {b} maps to unknown part {name}")
                M[j, PARTS.index(name)] = 1.0
                break
        else:
            raise AssertionError(f"bone {b} is in no part")
    return M


def segment_faces(faces: np.ndarray, bone_weights_dense: np.ndarray, bone_labels: list[str]) -> np.ndarray:
    """Assign each triangle the part with the largest skinning weight, then make every part
    connected: stray islands join the neighbouring part they share most edges with."""
    import trimesh

    vw = bone_weights_dense @ bone_part_matrix(bone_labels)  # (n, 16)
    labels = vw[faces].sum(axis=1).argmax(axis=1)
    adj = trimesh.graph.face_adjacency(faces)
    for _ in range(20):
        changed = False
        for part in range(len(PARTS)):
            sel = np.flatnonzero(labels == part)
            if len(sel) == 0:
                continue
            mask = (labels[adj[:, 0]] == part) & (labels[adj[:, 1]] == part)
            comps = trimesh.graph.connected_components(adj[mask], nodes=sel, min_len=1)
            if len(comps) <= 1:
                continue
            comps = sorted(comps, key=len, reverse=True)
            for comp in comps[1:]:
                inside = np.zeros(len(labels), bool)
                inside[comp] = True
                border = adj[inside[adj[:, 0]] ^ inside[adj[:, 1]]]
                other = np.where(inside[border[:, 0]], labels[border[:, 1]], labels[border[:, 0]])
                other = other[other != part]
                if len(other):
                    labels[comp] = np.bincount(other, minlength=len(PARTS)).argmax()
                    changed = True
        if not changed:
            break
    return labels

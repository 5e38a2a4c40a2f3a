"""Shared fixtures: small generated data sets (what the tool itself makes; no external data)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """4 poses + 2 bodies, seed 3, default tissue: (folder, manifest)."""
    from scape_sim.subjects import generate_datasets

    out = tmp_path_factory.mktemp("subjects")
    manifest = generate_datasets(out, n_poses=4, n_bodies=2, seed=3)
    return out, manifest

"""Shared fixtures: small generated data sets (what the tool itself makes; no external data)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_configure(config):
    """With pytest-xdist (``make test`` runs ``-n auto``), build anny's model data once in the
    controller before the workers start: anny writes its cache file in place, not atomically, so
    two workers building it at once on a fresh machine could read each other's half-written
    file. Warm (the cache exists) this costs about a second."""
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    from scape_sim.subjects import body_model

    body_model()


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """4 poses + 2 bodies, seed 3, default tissue: (folder, manifest)."""
    from scape_sim.subjects import generate_datasets

    out = tmp_path_factory.mktemp("subjects")
    manifest = generate_datasets(out, n_poses=4, n_bodies=2, seed=3)
    return out, manifest

"""The free space a single depth camera saw (scape_core.free_space) and the scan's camera."""

from __future__ import annotations

import numpy as np
import pytest

from scape_core.completion.free_space import FreeSpaceMap, FreeSpaceSettings
from scape_core.io.scan import Scan

SENSOR = np.array([0.0, -2.0, 0.0])
TOWARD = np.array([0.0, -1.0, 0.0])          # a normal facing the sensor


def _wall_with_gap(gap: float = 0.3, step: float = 0.004) -> np.ndarray:
    """Points of a 1 m x 1 m wall in the plane y = 0, facing the sensor 2 m away at -y, with a
    vertical gap ``gap`` m wide at x = 0 (the camera saw through it)."""
    u = np.arange(-0.5, 0.5 + 1e-9, step)
    X, Z = np.meshgrid(u, u, indexing="ij")
    keep = np.abs(X) > gap / 2
    return np.column_stack([X[keep], np.zeros(keep.sum()), Z[keep]])


@pytest.fixture(scope="module")
def wall():
    return FreeSpaceMap(_wall_with_gap(), SENSOR)


def test_a_point_in_front_of_the_measured_surface_is_in_free_space(wall):
    X = np.array([[0.3, -0.1, 0.1], [0.3, -0.05, 0.1], [0.3, -0.01, 0.1], [0.3, 0.2, 0.1]])
    v = wall.violation(X, np.tile(TOWARD, (4, 1)))
    m = wall.settings.margin
    assert v[0] == pytest.approx(0.1 - m, abs=0.01)         # 10 cm in front of the wall
    assert wall.violation(X[:1] - [0, 0.5, 0])[0] == pytest.approx(wall.settings.cap - m)   # capped
    assert v[1] == pytest.approx(0.05 - m, abs=0.01)
    assert v[2] == 0.0                                      # within the margin
    assert v[3] == 0.0                                      # behind the wall: hidden, allowed


def test_a_point_where_the_camera_saw_through_is_outside_the_silhouette(wall):
    X = np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0]])         # in the gap, on and behind the wall's plane
    v = wall.violation(X, np.tile(TOWARD, (2, 1)))
    assert (v > 0.05).all()                                 # ~15 cm from the gap's edges
    grazing = np.tile([1.0, 0.0, 0.0], (2, 1))              # a surface seen edge-on may drop out
    assert (wall.violation(X, grazing) == 0).all()
    assert (wall.violation(X) > 0.05).all()                 # no normals: every point is tested


def test_nothing_is_known_beyond_the_scans_image_box_or_behind_the_sensor(wall):
    X = np.array([[0.9, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0, -3.0, 0.0]])
    assert (wall.violation(X, np.tile(TOWARD, (3, 1))) == 0).all()


def test_the_area_fraction_and_the_margin_override(wall):
    X = np.array([[0.3, -0.2, 0.1], [0.3, 0.2, 0.1]])
    assert wall.area_fraction(X, np.array([1.0, 3.0])) == pytest.approx(0.25)
    assert wall.violation(X, margin=0.25)[0] == 0.0
    strict = FreeSpaceMap(_wall_with_gap(), SENSOR, FreeSpaceSettings(margin=0.0, cap=0.1))
    assert strict.violation(X)[0] == pytest.approx(0.1)     # capped


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="points"):
        FreeSpaceMap(np.zeros((5, 3)), SENSOR)
    with pytest.raises(ValueError, match="sensor"):
        FreeSpaceMap(_wall_with_gap(), [0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="behind the sensor"):
        FreeSpaceMap(np.vstack([_wall_with_gap(), [[0.0, -4.0, 0.0]]]), SENSOR)


def _scan(heads: list[dict], head_id: np.ndarray) -> Scan:
    n = len(head_id)
    return Scan(points=np.zeros((n, 3)), normals=np.tile(TOWARD, (n, 1)), head_id=head_id.astype(np.uint8),
                confidence=np.ones(n, np.float32), grid_index=np.zeros((n, 2), np.int32),
                range_grids=tuple(np.zeros((2, 2), np.float32) for _ in heads),
                head_names=tuple(h["name"] for h in heads), rig_name="test", settings={"rig": {"heads": heads}})


def test_the_scan_names_its_camera_only_for_a_single_depth_image():
    cam = {"name": "kinect", "kind": "camera", "position": [0.0, -2.4, 0.95]}
    stripe = {"name": "h1", "kind": "stripe", "position": [1.0, 0.0]}
    cam2 = {"name": "back", "kind": "camera", "position": [0.0, 2.4, 0.95]}
    assert np.allclose(_scan([cam], np.zeros(4)).camera_position(), [0.0, -2.4, 0.95])
    assert _scan([stripe], np.zeros(4)).camera_position() is None
    assert _scan([cam, cam2], np.array([0, 1, 0, 1])).camera_position() is None
    assert np.allclose(_scan([cam, cam2], np.array([1, 1])).camera_position(), [0.0, 2.4, 0.95])
    bare = Scan(points=np.zeros((2, 3)), normals=np.zeros((2, 3)), head_id=np.zeros(2, np.uint8),
                confidence=np.ones(2, np.float32), grid_index=np.zeros((2, 2), np.int32),
                range_grids=(np.zeros((2, 2), np.float32),), head_names=("h",), rig_name="x")
    assert bare.camera_position() is None

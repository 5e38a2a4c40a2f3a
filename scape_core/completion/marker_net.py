"""A learned estimate of where the mocap markers lie on a body seen in a single depth view: a
fast start for the marker-free fit.

The same small convolutional network as the heading estimate (:mod:`scape_core.completion.heading_net`)
reads the view image (:mod:`scape_core.completion.view_image`) and gives the positions of named
surface markers (the Vicon plug-in-gait names of the model's marker map) in the view frame
(across, up, depth; metres): the ones the sensor saw and the ones it did not. Those "virtual
clicks" place the model as markers do (:func:`scape_core.completion.init.init_from_markers` and a
markers-only fit), in well under a second, where the articulated search takes seconds; the scan
fit then starts from there without them (``init.method = "learned"``, :mod:`scape_core.completion.complete`).

A multi-view scan (the WBX's four heads, front and back) is read one view at a time and each
marker's world position is the median over the views that give one.

The weights ship as ``scape_core/data/marker_net.npz`` (float16 arrays and a JSON ``meta`` with
the marker names, the command and seed that trained them, and the held-out error), trained on
simulated Kinect views of people of a surveyed population in hard and ordinary poses at every
heading by ``scape learn-markers``. Another weights file: ``init.marker_net`` in the completion
settings, or ``SCAPE_MARKER_NET``. torch runs the network on the CPU in a few milliseconds a view.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np

from scape_core.completion.heading_net import load_weights, weights_file
from scape_core.completion.view_image import view_image
from scape_core.errors import InputError

#: channels of the regressor's convolution layers (each halves the image), and its hidden units
CHANNELS = (2, 32, 64, 128, 128)
HIDDEN = 512
#: the shipped weights
DEFAULT_WEIGHTS = "marker_net.npz"
#: a view with fewer points than this gives no estimate in :func:`estimate_markers_views`
MIN_VIEW_POINTS = 500


def mirror_name(name: str) -> str:
    """The marker's name on the other side of the body: L... <-> R..., a midline name itself."""
    if name[:1] in "LR" and len(name) > 1:
        return ("R" if name[0] == "L" else "L") + name[1:]
    return name


def mirrored_names(names: Sequence[str]) -> list[str]:
    """The markers of ``names`` whose mirror image is among them or on the midline (the ones a
    left-right flipped view can be labelled with), in order."""
    have = set(names)
    return [n for n in names if mirror_name(n) in have]


def mirror_permutation(names: Sequence[str]) -> np.ndarray:
    """(M,) index of every marker's mirror partner in ``names`` (each must have one)."""
    pos = {n: i for i, n in enumerate(names)}
    return np.array([pos[mirror_name(n)] for n in names], np.int64)


def build_network(n_markers: int):
    """The untrained regressor: convolutions as the heading network's with ``CHANNELS``, then
    HIDDEN -> 3 n_markers."""
    from scape_core.completion.heading_net import build_network as conv_network

    return conv_network(3 * n_markers, HIDDEN, CHANNELS)


def save_weights(path: str | Path, net, meta: dict) -> None:
    """The regressor's parameters and ``meta`` (must hold ``"markers"``: the names) in an npz,
    atomically."""
    from scape_core.completion.heading_net import save_weights as save

    if not meta.get("markers"):
        raise ValueError("meta must name the markers")
    save(path, net, meta)


def weights_path(path: str | Path | None = None) -> Path:
    """The weights file: ``path``, else ``$SCAPE_MARKER_NET``, else the shipped one."""
    return weights_file(path, "SCAPE_MARKER_NET", DEFAULT_WEIGHTS)


@lru_cache(maxsize=4)
def load_network(path: str):
    """(torch module in eval mode, meta dict) from a weights file; InputError naming the file and
    what is wrong."""
    return load_weights(path, lambda meta: build_network(len(meta["markers"])), "marker network",
                        "scape learn-markers")


@dataclass(frozen=True)
class MarkerEstimate:
    """names (M,) and positions (M, 3) m (world) of the estimated markers; views: how many views
    gave each one (M,); spread (M,) m: the largest distance of a view's estimate from the median
    (0 for a single view); rms (M,) m or None: each marker's RMS error on the network's held-out
    training views."""

    names: list[str]
    positions: np.ndarray
    views: np.ndarray
    spread: np.ndarray
    rms: np.ndarray | None = None

    def weights(self) -> np.ndarray:
        """(M,) relative weights of the markers in a fit, in (0, 1]: the inverse square of each
        marker's held-out RMS error (``rms`` m, from the weights' meta), the most reliable 1;
        all 1 without it."""
        if self.rms is None:
            return np.ones(len(self.names))
        r = np.maximum(np.asarray(self.rms, np.float64), 1e-3)
        return (r.min() / r) ** 2

    def as_markers(self, marker_map: dict | None = None) -> dict[str, np.ndarray]:
        """name -> (3,) m, only the names in ``marker_map`` when one is given."""
        return {n: p for n, p in zip(self.names, self.positions) if marker_map is None or n in marker_map}

    def to_dict(self) -> dict:
        return {"markers": len(self.names), "views": int(self.views.max()) if len(self.views) else 0,
                "median_view_spread_mm": float(np.median(self.spread) * 1e3) if len(self.spread) else 0.0}


def predict_view(points: np.ndarray, normals: np.ndarray, sensor_position: np.ndarray | None = None,
                 weights: str | Path | None = None) -> tuple[list[str], np.ndarray]:
    """(names (M,), world positions (M, 3) m) of one single view (points, normals (p, 3) m,
    normals toward the sensor; sensor_position (3,) m or None)."""
    import torch

    net, meta = load_network(str(weights_path(weights)))
    vi = view_image(points, normals, sensor_position)
    with torch.no_grad():
        out = net(torch.from_numpy(vi.image[None]))[0].numpy().astype(np.float64)
    return list(meta["markers"]), vi.from_view(out.reshape(-1, 3))


def _rms(weights: str | Path | None, n: int) -> np.ndarray | None:
    """The weights' per-marker held-out RMS error (m), or None when the meta has none."""
    r = load_network(str(weights_path(weights)))[1].get("marker_rms_mm")
    return None if r is None or len(r) != n else np.asarray(r, np.float64) * 1e-3


def estimate_markers(points: np.ndarray, normals: np.ndarray, sensor_position: np.ndarray | None = None,
                     weights: str | Path | None = None) -> MarkerEstimate:
    """The marker estimate of a single-view scan (:func:`predict_view`)."""
    names, X = predict_view(points, normals, sensor_position, weights)
    return MarkerEstimate(names, X, np.ones(len(names), np.int64), np.zeros(len(names)), _rms(weights, len(names)))


def estimate_markers_views(points: np.ndarray, normals: np.ndarray, views: Sequence[tuple[np.ndarray, np.ndarray]],
                           weights: str | Path | None = None) -> MarkerEstimate | None:
    """One marker estimate from several views of a scan: views [(indices (k,) of the points one
    sensor saw, its position (3,) m)]; every view with at least ``MIN_VIEW_POINTS`` points is read
    on its own (:func:`predict_view`) and each marker's position is the per-axis median over them.
    None when no view is large enough."""
    P, N = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    names, per = None, []
    for idx, pos in views:
        idx = np.asarray(idx)
        if len(idx) < MIN_VIEW_POINTS:
            continue
        try:
            names, X = predict_view(P[idx], N[idx], np.asarray(pos, np.float64), weights)
        except InputError:              # a view without a horizontal direction (a sensor above)
            continue
        per.append(X)
    if not per:
        return None
    A = np.stack(per)                                     # (v, M, 3)
    med = np.median(A, axis=0)
    spread = np.linalg.norm(A - med[None], axis=2).max(0)
    return MarkerEstimate(list(names), med, np.full(len(names), len(per), np.int64), spread,
                          _rms(weights, len(names)))

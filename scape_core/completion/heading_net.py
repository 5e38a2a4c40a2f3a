"""A learned estimate of which way a person faces in a single depth view, for the marker-free search.

A torso is nearly front-back symmetric, so the articulated search's trunk score barely tells a
person facing the sensor from one turned away, and its limb scores then build the body the wrong
way round (docs/completion.md). A small convolutional network reads the view image
(:mod:`scape_core.completion.view_image`) and gives a probability for each of ``BINS`` headings
(the trunk's facing relative to the direction toward the sensor); the search starts its trunk
from the likely headings only (:func:`start_yaws`).

The weights ship as ``scape_core/data/heading_net.npz`` (float16 arrays, no pickle), trained on
simulated Kinect views of people of a surveyed population in hard and ordinary poses at every
heading by ``scape learn-heading`` (the testbed's trainer; the command and seed are in
the file's ``meta``). Another weights file: ``init.heading_net`` in the completion settings, or
``SCAPE_HEADING_NET``. torch (installed for the body model) runs the network on the CPU, in
about 5 ms a view.

Conventions: the template stands along z and faces -y (the scanner convention the search assumes);
angles in radians unless named ``_deg``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scape_core.completion.view_image import SIZE, view_image
from scape_core.errors import InputError

#: heading classes, evenly spaced over the full circle (bin k: k * 360 / BINS degrees)
BINS = 16
#: channels of the convolution layers (each halves the image)
CHANNELS = (2, 16, 32, 64, 64)
#: hidden units of the classifier
HIDDEN = 128
#: the template's forward axis (the scanner convention: the subject faces -y)
TEMPLATE_FORWARD = np.array([0.0, -1.0, 0.0])
#: the shipped weights
DEFAULT_WEIGHTS = "heading_net.npz"


def build_network(outputs: int = BINS, hidden: int = HIDDEN, channels: tuple[int, ...] = CHANNELS):
    """The untrained torch module: conv(5x5, stride 2) then three conv(3x3, stride 2), each with ReLU,
    (64, 4, 4) -> ``hidden`` -> ``outputs`` (the heading's BINS logits; the marker estimate's
    coordinates, :mod:`scape_core.completion.marker_net`, with its own ``channels``)."""
    import torch.nn as nn

    layers: list = []
    for k, (a, b) in enumerate(zip(channels[:-1], channels[1:])):
        ks = 5 if k == 0 else 3
        layers += [nn.Conv2d(a, b, ks, stride=2, padding=ks // 2), nn.ReLU()]
    side = SIZE // 2 ** (len(channels) - 1)
    layers += [nn.Flatten(), nn.Linear(channels[-1] * side * side, hidden), nn.ReLU(), nn.Linear(hidden, outputs)]
    return nn.Sequential(*layers)


def save_weights(path: str | Path, net, meta: dict) -> None:
    """The network's parameters as float16 arrays plus ``meta`` (JSON) in an npz, atomically."""
    from scape_core.io.files import save_npz

    arrays = {f"p{i:02d}": p.detach().cpu().numpy().astype(np.float16) for i, p in enumerate(net.parameters())}
    save_npz(path, meta=np.array(json.dumps(meta)), **arrays)


def weights_path(path: str | Path | None = None) -> Path:
    """The weights file: ``path``, else ``$SCAPE_HEADING_NET``, else the shipped one."""
    return weights_file(path, "SCAPE_HEADING_NET", DEFAULT_WEIGHTS)


def weights_file(path: str | Path | None, env: str, shipped: str) -> Path:
    """``path``, else the environment variable ``env``, else ``scape_core/data/<shipped>``."""
    if path:
        return Path(path)
    value = os.environ.get(env)
    if value:
        return Path(value)
    return Path(str(resources.files("scape_core") / "data" / shipped))


@lru_cache(maxsize=4)
def load_network(path: str):
    """(torch module in eval mode, meta dict) from a weights file; InputError naming the file and
    what is wrong."""
    return load_weights(path, lambda meta: build_network(), "heading network", "scape learn-heading")


def load_weights(path: str, build: Callable[[dict], Any], what: str, command: str):
    """(torch module ``build(meta)`` in eval mode with the file's parameters, meta dict) from a
    weights file written by :func:`save_weights`; InputError naming the file and what is wrong
    (``what``: the network's name; ``command``: the one that trains it)."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no {what} weights (train them with `{command}`)")
    try:
        d = np.load(p, allow_pickle=False)
        meta = json.loads(str(d["meta"]))
        params = [d[k] for k in sorted(k for k in d.files if k.startswith("p"))]
        net = build(meta)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{p}: not a {what} weights file ({e})")
    shapes = [tuple(q.shape) for q in net.parameters()]
    if [tuple(a.shape) for a in params] != shapes:
        raise InputError(f"{p}: parameter shapes {[a.shape for a in params]} do not match the network's {shapes}")
    with torch.no_grad():
        for q, a in zip(net.parameters(), params):
            q.copy_(torch.from_numpy(a.astype(np.float32)))
    net.eval()
    return net, meta


@dataclass(frozen=True)
class HeadingEstimate:
    """probabilities (BINS,) of the trunk facing each bin's heading relative to the sensor
    direction; toward_yaw (rad): the direction toward the sensor's angle about z (from +x)."""

    probabilities: np.ndarray
    toward_yaw: float

    @property
    def bin_deg(self) -> np.ndarray:
        return np.arange(BINS) * 360.0 / BINS

    def relative_deg(self) -> float:
        """The most likely relative heading (degrees; circular mean of the best bin and its
        neighbours)."""
        k = int(np.argmax(self.probabilities))
        idx = np.array([k - 1, k, k + 1]) % BINS
        a = np.radians(self.bin_deg[idx])
        w = self.probabilities[idx]
        return float(np.degrees(np.arctan2((w * np.sin(a)).sum(), (w * np.cos(a)).sum())) % 360.0)

    def template_yaw(self, relative_deg: float) -> float:
        """The yaw (rad, about z) that turns the template (facing -y) to face ``relative_deg``
        from the sensor direction."""
        facing = self.toward_yaw + np.radians(relative_deg)
        return float(facing - np.arctan2(TEMPLATE_FORWARD[1], TEMPLATE_FORWARD[0]))

    def to_dict(self) -> dict:
        return {"relative_deg": self.relative_deg(), "confidence": float(self.probabilities.max()),
                "toward_yaw_deg": float(np.degrees(self.toward_yaw)),
                "probabilities": [round(float(p), 4) for p in self.probabilities]}


def estimate_heading(points: np.ndarray, normals: np.ndarray, sensor_position: np.ndarray | None = None,
                     weights: str | Path | None = None) -> HeadingEstimate:
    """The heading estimate of a single-view scan (points, normals (p, 3) m, normals toward the
    sensor; sensor_position (3,) m or None) from the network in ``weights`` (:func:`weights_path`)."""
    import torch

    net, _ = load_network(str(weights_path(weights)))
    vi = view_image(points, normals, sensor_position)
    with torch.no_grad():
        logits = net(torch.from_numpy(vi.image[None]))[0].numpy().astype(np.float64)
    p = np.exp(logits - logits.max())
    return HeadingEstimate(p / p.sum(), vi.toward_yaw)


#: a view with fewer points than this gives no estimate of its own in :func:`estimate_heading_views`
MIN_VIEW_POINTS = 500
#: added to every bin's probability before the views' estimates multiply (one view's confident
#: mistake cannot veto the others)
VIEW_FLOOR = 0.01


def probability_at(est: HeadingEstimate, relative_deg: np.ndarray) -> np.ndarray:
    """The estimate's bin probabilities at relative headings (degrees, any shape), interpolated
    linearly between neighbouring bins round the circle."""
    x = (np.asarray(relative_deg, np.float64) % 360.0) / (360.0 / BINS)
    k0 = np.floor(x).astype(np.int64) % BINS
    f = x - np.floor(x)
    p = est.probabilities
    return (1.0 - f) * p[k0] + f * p[(k0 + 1) % BINS]


def views_all_around(points: np.ndarray, positions: list[np.ndarray]) -> bool:
    """Whether sensors at ``positions`` ((3,) m each) see the body (points (p, 3) m) from all
    round: the horizontal directions from the points' centroid to them leave no gap of 180
    degrees or more (four WBX heads: yes; front and back, or two front heads: no)."""
    c = np.asarray(points, np.float64).mean(0)
    a = np.sort([np.arctan2(p[1] - c[1], p[0] - c[0]) for p in positions])
    if len(a) < 3:
        return False
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
    return bool(gaps.max() < np.pi - 1e-6)


def estimate_heading_views(points: np.ndarray, normals: np.ndarray, views: list[tuple[np.ndarray, np.ndarray]],
                           weights: str | Path | None = None) -> HeadingEstimate | None:
    """One heading estimate from several views of one scan (a partial multi-head scan: front and
    back, two heads of four): views [(indices (k,) of the points one sensor saw, its position (3,)
    m)]. Every view with at least ``MIN_VIEW_POINTS`` points is read on its own
    (:func:`estimate_heading`, in its sensor's direction); each view's probabilities, taken at the
    body facings of the largest view's bins (:func:`probability_at`), plus ``VIEW_FLOOR``,
    multiply (the views are independent evidence) and are normalised. The estimate is relative to
    the largest view's sensor direction; None when no view is large enough."""
    P, N = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    ests = []
    for idx, pos in sorted(views, key=lambda v: -len(v[0])):
        if len(idx) >= MIN_VIEW_POINTS:
            ests.append(estimate_heading(P[idx], N[idx], np.asarray(pos, np.float64), weights))
    if not ests:
        return None
    ref = ests[0]
    facing = ref.toward_yaw + np.radians(np.arange(BINS) * 360.0 / BINS)
    p = np.ones(BINS)
    for e in ests:
        p *= probability_at(e, np.degrees(facing - e.toward_yaw)) + VIEW_FLOOR
    return HeadingEstimate(p / p.sum(), ref.toward_yaw)


#: a mode of the estimate: its peak bin and this many bins either side
MODE_HALF_WIDTH = 2
#: a mode starts the search only when it holds at least this much of the probability
MODE_MIN_MASS = 0.15


def heading_modes(est: HeadingEstimate, max_modes: int = 3) -> list[tuple[float, float]]:
    """[(relative heading (degrees), probability mass)] of the estimate's modes, most probable
    first: every circular local maximum of the bin probabilities, its heading the circular mean of
    the bins within ``MODE_HALF_WIDTH`` of it and its mass their sum; modes under
    ``MODE_MIN_MASS`` are left out (the best one never), at most ``max_modes``."""
    p = est.probabilities
    w = MODE_HALF_WIDTH
    modes = []
    for k in range(BINS):
        if p[k] >= p[(k - 1) % BINS] and p[k] > p[(k + 1) % BINS]:
            idx = np.arange(k - w, k + w + 1) % BINS
            a = np.radians(idx * 360.0 / BINS)
            mean = float(np.degrees(np.arctan2((p[idx] * np.sin(a)).sum(), (p[idx] * np.cos(a)).sum())) % 360.0)
            modes.append((mean, float(p[idx].sum())))
    modes.sort(key=lambda m: -m[1])
    return [m for i, m in enumerate(modes[:max_modes]) if i == 0 or m[1] >= MODE_MIN_MASS]


def start_yaws(est: HeadingEstimate, max_modes: int = 3) -> list[float]:
    """Template yaws (rad) to start the trunk search from: one per mode of the estimate
    (:func:`heading_modes`), most probable first."""
    return [est.template_yaw(h) for h, _ in heading_modes(est, max_modes)]


def heading_support(info: dict, root_rotation: np.ndarray) -> tuple[float, float]:
    """(relative heading (degrees) of a fitted body, the estimate's probability of it): the body's
    facing is its root part's rotation (3, 3) applied to the template's forward axis; the
    probability is that of its nearest bin and both neighbours. ``info``: a
    :meth:`HeadingEstimate.to_dict`."""
    f = np.asarray(root_rotation, np.float64) @ TEMPLATE_FORWARD
    a = np.radians(info["toward_yaw_deg"])
    rel = float(np.degrees(np.arctan2(f[1], f[0]) - a) % 360.0)
    k = int(round(rel / (360.0 / BINS))) % BINS
    p = np.asarray(info["probabilities"], np.float64)
    return rel, float(p[[(k - 1) % BINS, k, (k + 1) % BINS]].sum())

"""Training of the learned marker estimate (:mod:`scape_core.completion.marker_net`) on the
simulated single views of :mod:`scape_sim.heading_training` (the same people, poses, headings and
camera placements; each view labelled with the true markers' positions in its view frame).

Only the simulation knows where the markers lie; the method gets the trained weights. The views
come from the training seeds (the check sets' sealed seed is refused by
:func:`scape_sim.heading_training.training_views`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from scape_core.errors import InputError
from scape_sim.heading_training import TrainingViews, augment, train_loop

#: smooth-L1 transition (m): quadratic below, linear above
HUBER_M = 0.02
#: largest shift (pixels) of the training augmentation, each way
MAX_SHIFT = 2


def marker_names() -> list[str]:
    """The trained markers: :data:`scape_sim.mocap.MARKER_NAMES` that have a mirror partner (or lie
    on the midline), so that a flipped view can be labelled."""
    from scape_core.completion.marker_net import mirrored_names
    from scape_sim.mocap import MARKER_NAMES

    return mirrored_names(MARKER_NAMES)


def labels(views: TrainingViews) -> tuple[list[str], np.ndarray]:
    """(names (M,), labels (n, M, 3) float32 m) of views made with markers."""
    from scape_sim.mocap import MARKER_NAMES

    if views.markers is None:
        raise InputError("the training views carry no marker positions (made before markers were recorded): "
                         "make them again")
    names = marker_names()
    idx = [MARKER_NAMES.index(n) for n in names]
    return names, np.ascontiguousarray(views.markers[:, idx], np.float32)


def marker_errors(net, images: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """(n, M) distances (m) between the network's markers and the labels Y (n, M, 3)."""
    import torch

    with torch.no_grad():
        out = net(torch.from_numpy(images)).numpy().reshape(Y.shape)
    return np.linalg.norm(out - Y, axis=2)


def train_marker_network(views: TrainingViews, epochs: int = 40, seed: int = 0, validation: float = 0.1,
                         progress: Callable[[int, int, str], None] | None = None):
    """Train :func:`scape_core.completion.marker_net.build_network` on views (smooth-L1 loss on
    the view-frame coordinates, Adam with a cosine schedule; each batch also mirrored left-right,
    the across coordinate negated and left and right markers swapped, and shifted by up to
    ``MAX_SHIFT`` pixels with the labels moved alike). A ``validation`` fraction is held out.
    Returns (net, names, report: validation views, mean / median / p90 marker error in mm, each
    marker's RMS error in mm (``marker_rms_mm``, the fit's weights of the learned markers), and the
    mean on the views' hard poses)."""
    import torch

    from scape_core.completion.marker_net import build_network, mirror_permutation
    from scape_core.completion.view_image import SIZE, WINDOW_M

    names, Yall = labels(views)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n = len(Yall)
    order = rng.permutation(n)
    n_val = int(round(validation * n))
    val, tr = order[:n_val], order[n_val:]
    X = torch.from_numpy(views.images[tr])
    Y = torch.from_numpy(Yall[tr])
    perm = torch.from_numpy(mirror_permutation(names))
    sign = torch.tensor([-1.0, 1.0, 1.0])
    pix = WINDOW_M / SIZE
    net = build_network(len(names))
    with torch.no_grad():
        net[-1].bias.copy_(Y.mean(0).reshape(-1))
    loss_fn = torch.nn.SmoothL1Loss(beta=HUBER_M)

    def batch_loss(idx):
        xb, flip, dx, dy = augment(X[idx], rng, MAX_SHIFT)
        yb = Y[idx]
        yb = torch.where(flip[:, None, None], yb[:, perm] * sign, yb) + torch.tensor([dx * pix, -dy * pix, 0.0])
        return loss_fn(net(xb), yb.reshape(len(idx), -1))

    train_loop(net, len(tr), epochs, rng, batch_loss, progress, digits=4)
    report = {"train_views": int(len(tr)), "validation_views": int(n_val)}
    if n_val:
        e = marker_errors(net, views.images[val], Yall[val]) * 1e3
        hard = np.array([views.names[i].endswith("~") and not views.names[i].startswith("scan_stance")
                         for i in val])
        report.update(mean_error_mm=float(e.mean()), median_error_mm=float(np.median(e)),
                      marker_rms_mm=[round(float(x), 1) for x in np.sqrt((e ** 2).mean(0))],
                      p90_error_mm=float(np.percentile(e, 90)),
                      per_view_mean_mm=float(np.median(e.mean(1))))
        if hard.any():
            report["hard_pose_mean_mm"] = float(e[hard].mean())
    return net, names, report

"""Training views for the learned heading estimate (:mod:`scape_core.completion.heading_net`), and its training.

The simulation knows which way every simulated person faces; the method does not. This module
makes labelled single views, ``scape learn-heading`` trains the small network on them, and the
weights ship with scape_core (``scape_core/data/heading_net.npz``), reproducible from the
command and its seed. Each view:

- a person of the survey population (:func:`scape_sim.population.sample_population`);
- a pose: a hard pose (:data:`scape_sim.poses.HARD_POSE_LIBRARY`) jittered by up to
  ``HARD_JITTER_DEG`` (wider than the check sets' 5 degrees), a library mixture
  (:func:`scape_sim.poses.sample_poses`) or the scanning stance, in the proportions of ``MIX``;
- a heading uniform over the full circle, and a single Kinect placed as a person would set it up
  (the check sets' distribution of distance, height, aim and lateral offset: :data:`scape_sim.checkset.WORLD`);
- the scan with the sensor's noise (:func:`scape_sim.scanner.scan_mesh`), turned into the
  method's own view image (:func:`scape_core.completion.view_image.view_image`);
- the label: the trunk's facing direction (the mean of the chest's and the pelvis's forward axes,
  horizontal) relative to the direction toward the sensor, in radians.

Training draws its own seeds (``TRAIN_SEED`` by default); the check sets' sealed seed is refused,
so no check case is ever trained on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from scape_core.errors import InputError

#: default seed of the training views (never the check sets' sealed seed)
TRAIN_SEED = 7
#: people drawn per 100 views (each person's rest shape is built once and reused)
PEOPLE_PER_100 = 12
#: jitter (degrees) of the hard poses in training
HARD_JITTER_DEG = 12.0
#: fractions of hard poses, library mixtures and the scanning stance
MIX = (0.5, 0.35, 0.15)
#: the template's (and every rest pose's) forward axis
FORWARD = np.array([0.0, -1.0, 0.0])


@dataclass(frozen=True)
class TrainingViews:
    """images (n, 2, S, S) float32; headings (n,) rad, relative to the sensor; names (n,) of the poses;
    markers (n, M, 3) float32 or None: the :data:`scape_sim.mocap.MARKER_NAMES` markers' positions
    on the true surface in each view's frame (m; :meth:`ViewImage.to_view
    <scape_core.completion.view_image.ViewImage.to_view>`), the labels of the learned marker
    estimate (:mod:`scape_core.completion.marker_net`)."""

    images: np.ndarray
    headings: np.ndarray
    names: list[str]
    markers: np.ndarray | None = None


def _draw_poses(n: int, rng: np.random.Generator) -> list[tuple[str, object]]:
    from scape_sim import poses as P

    kinds = rng.choice(3, size=n, p=MIX)
    hard = iter(P.sample_hard_poses(max(1, int((kinds == 0).sum())), rng, jitter_deg=HARD_JITTER_DEG))
    lib = P.sample_poses(max(1, int((kinds == 1).sum())) + len(P.POSE_LIBRARY), rng)[len(P.POSE_LIBRARY):]
    lib_it = iter(lib)
    stance = P.named_pose("scan_stance")
    out = []
    for k in kinds:
        if k == 0:
            out.append(next(hard))
        elif k == 1:
            out.append(next(lib_it))
        else:
            out.append(("scan_stance~", P.perturb_pose(stance, rng, 5.0)))
    return out


def trunk_facing(part_rotations: np.ndarray) -> np.ndarray:
    """(3,) the trunk's forward direction: the mean of the chest's and the pelvis's rotated forward
    axes (part_rotations (16, 3, 3) in :data:`scape_sim.subjects.PARTS` order)."""
    from scape_sim.subjects import PARTS

    f = sum(part_rotations[PARTS.index(p)] @ FORWARD for p in ("chest", "pelvis"))
    return f / max(np.linalg.norm(f), 1e-12)


#: views drawn from one random stream (a chunk); chunks run in parallel with the same result
CHUNK = 200


def training_views(n: int, seed: int = TRAIN_SEED, workers: int = 0,
                   progress: Callable[[int, int, str], None] | None = None) -> TrainingViews:
    """``n`` labelled single views (module docstring), the same for the same (n, seed) whatever
    the ``workers`` (forked processes; 0: as many as CPUs): chunks of ``CHUNK`` views, each from
    its own random streams. ``progress(done, total, "views")`` after each chunk."""
    from scape_core.parallel import fork_map
    from scape_sim.checkset import CHECK_SEED

    if seed == CHECK_SEED:
        raise InputError(f"--seed: {CHECK_SEED} is the check sets' sealed seed; training never uses it")
    if not 1 <= n <= 100_000:
        raise InputError(f"--views: expected 1..100000, got {n}")
    sizes = [min(CHUNK, n - a) for a in range(0, n, CHUNK)]
    parts: list[TrainingViews] = []
    batch = max(1, workers) if workers else 2
    for a in range(0, len(sizes), batch):
        parts += fork_map(_chunk, [(seed, j, sizes[j]) for j in range(a, min(a + batch, len(sizes)))], workers)
        if progress:
            progress(sum(len(p.headings) for p in parts), n, "views")
    markers = None if any(p.markers is None for p in parts) else np.concatenate([p.markers for p in parts])
    return TrainingViews(np.concatenate([p.images for p in parts]), np.concatenate([p.headings for p in parts]),
                         [x for p in parts for x in p.names], markers)


def _chunk(seed: int, j: int, n: int) -> TrainingViews:
    """One chunk of views: random streams from (seed, j)."""
    from scape_core.completion.view_image import relative_heading, view_image
    from scape_sim.checkset import WORLD
    from scape_sim.mocap import marker_vertices
    from scape_sim.population import sample_population
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import Phenotype, body_model

    streams = np.random.default_rng([seed, 31337, j]).integers(0, 2**63, size=5)
    person_rng, pose_rng, heading_rng, camera_rng, scan_rng = (np.random.default_rng(s) for s in streams)
    model = body_model()
    people = sample_population(max(2, n * PEOPLE_PER_100 // 100), person_rng, model)
    poses = _draw_poses(n, pose_rng)
    headings = heading_rng.uniform(0.0, 360.0, size=n)
    base = load_rig("kinect_v1_front")
    rests: dict[int, object] = {}
    imgs, labels, names, marks = [], [], [], []
    mv = marker_vertices()
    w = WORLD
    for i in range(n):
        k = i % len(people)
        if k not in rests:
            rests[k] = model.rest_shape(Phenotype(**people[k].phenotype))
        inst = model.pose(rests[k], poses[i][1], w.tissue, heading_deg=float(headings[i]))
        u = camera_rng.uniform(size=4)
        rig = base.with_camera_placement(
            w.camera_distance_m[0] + (w.camera_distance_m[1] - w.camera_distance_m[0]) * u[0],
            w.camera_height_m[0] + (w.camera_height_m[1] - w.camera_height_m[0]) * u[1],
            people[k].height_m * (w.aim_fraction[0] + (w.aim_fraction[1] - w.aim_fraction[0]) * u[2]),
            w.lateral_m * (2 * u[3] - 1))
        scan, _ = scan_mesh(inst.vertices, model.faces, rig, seed=int(scan_rng.integers(2**31)),
                            compute_coverage=False)
        if scan.n_points < 200:
            continue
        vi = view_image(scan.points, scan.normals, scan.camera_position())
        imgs.append(vi.image)
        labels.append(relative_heading(trunk_facing(inst.part_rotations), vi.toward))
        names.append(poses[i][0])
        marks.append(vi.to_view(inst.vertices[mv]).astype(np.float32))
    return TrainingViews(np.stack(imgs), np.asarray(labels), names, np.stack(marks))


def save_views(path: str | Path, views: TrainingViews, seed: int) -> None:
    """Write views to an npz (atomically)."""
    from scape_core.io.files import save_npz

    extra = {} if views.markers is None else {"markers": views.markers}
    save_npz(path, images=views.images, headings=views.headings, names=np.array(views.names), seed=np.int64(seed),
             **extra)


def load_views(path: str | Path) -> TrainingViews:
    """Views written by :func:`save_views`."""
    d = np.load(path)
    for key in ("images", "headings", "names"):
        if key not in d:
            raise InputError(f"{path}: no field {key!r}: not a file of training views (scape learn-heading --views-out)")
    return TrainingViews(d["images"], d["headings"], [str(x) for x in d["names"]],
                         d["markers"] if "markers" in d else None)


def soft_labels(headings: np.ndarray, sigma_bins: float = 0.75) -> np.ndarray:
    """(n, BINS) targets: a wrapped Gaussian over the bins around each heading (rad)."""
    from scape_core.completion.heading_net import BINS

    centres = np.arange(BINS) * 2 * np.pi / BINS
    d = np.angle(np.exp(1j * (headings[:, None] - centres[None])))          # wrapped, rad
    w = np.exp(-0.5 * (d / (sigma_bins * 2 * np.pi / BINS)) ** 2)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


def heading_errors_deg(net, images: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """(n,) absolute angle (degrees) between each view's best-bin heading and its label."""
    import torch

    from scape_core.completion.heading_net import BINS

    with torch.no_grad():
        k = net(torch.from_numpy(images)).argmax(1).numpy()
    d = np.angle(np.exp(1j * (k * 2 * np.pi / BINS - headings)))
    return np.degrees(np.abs(d))


def augment(xb, rng: np.random.Generator, max_shift: int = 2):
    """A training batch of view images (b, 2, S, S) torch, half of them (at random) mirrored left
    to right, then all shifted by one random (dx, dy) of up to ``max_shift`` pixels each way
    (rolled). Returns (images, flip (b,) bool torch, dx, dy): the labels must follow."""
    import torch

    flip = torch.from_numpy(rng.random(len(xb)) < 0.5)
    xb = torch.where(flip[:, None, None, None], xb.flip(-1), xb)
    dx, dy = (int(v) for v in rng.integers(-max_shift, max_shift + 1, size=2))
    return torch.roll(xb, shifts=(dy, dx), dims=(-2, -1)), flip, dx, dy


def train_loop(net, n_train: int, epochs: int, rng: np.random.Generator, batch_loss: Callable,
               progress: Callable[[int, int, str], None] | None = None, digits: int = 3) -> None:
    """Adam (lr 2e-3, weight decay 1e-5) with a cosine schedule over ``epochs`` passes of batches
    of 64 of the ``n_train`` training views, in an order drawn from rng each pass;
    ``batch_loss(indices)`` -> the batch's mean loss (a torch scalar). ``progress(epoch, epochs,
    "epoch loss ...")`` after each pass. Leaves the network in eval mode."""
    import torch

    opt = torch.optim.Adam(net.parameters(), lr=2e-3, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    batch = 64
    for ep in range(epochs):
        net.train()
        perm = torch.from_numpy(rng.permutation(n_train))
        total = 0.0
        for a in range(0, n_train, batch):
            idx = perm[a:a + batch]
            loss = batch_loss(idx)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        sched.step()
        if progress:
            progress(ep + 1, epochs, f"epoch loss {total / n_train:.{digits}f}")
    net.eval()


def train_network(views: TrainingViews, epochs: int = 30, seed: int = 0, validation: float = 0.1,
                  progress: Callable[[int, int, str], None] | None = None):
    """Train :func:`scape_core.completion.heading_net.build_network` on views (soft-label cross
    entropy, Adam, each batch also mirrored left-right with the heading negated, and shifted by up
    to two pixels). A ``validation`` fraction is held out. Returns (net, report dict: validation
    views, median error and the fractions within 22.5 / 45 degrees and over 135 (front-back flips))."""
    import torch

    from scape_core.completion.heading_net import build_network

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n = len(views.headings)
    order = rng.permutation(n)
    n_val = int(round(validation * n))
    val, tr = order[:n_val], order[n_val:]
    X = torch.from_numpy(views.images[tr])
    H = views.headings[tr]
    Y = torch.from_numpy(soft_labels(H))
    Ym = torch.from_numpy(soft_labels(-H))                                   # mirrored views
    net = build_network()

    def batch_loss(idx):
        xb, flip, _, _ = augment(X[idx], rng)
        yb = torch.where(flip[:, None], Ym[idx], Y[idx])
        return -(yb * torch.log_softmax(net(xb), 1)).sum(1).mean()

    train_loop(net, len(tr), epochs, rng, batch_loss, progress, digits=3)
    report = {"train_views": int(len(tr)), "validation_views": int(n_val)}
    if n_val:
        e = heading_errors_deg(net, views.images[val], views.headings[val])
        report.update(median_error_deg=float(np.median(e)), within_22_5=float((e <= 22.5).mean()),
                      within_45=float((e <= 45).mean()), flips_over_135=float((e > 135).mean()))
    return net, report

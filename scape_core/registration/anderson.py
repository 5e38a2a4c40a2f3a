"""Anderson acceleration of fixed-point iterations (the registration's ICP iterations).

Shapes: iterates are arrays of any one shape, float64.
"""

from __future__ import annotations

import numpy as np


class Anderson:
    """Anderson acceleration of a fixed-point iteration x <- G(x) (Walker & Ni 2011, type II; as
    Peng et al. 2018 use it for local-global geometry solvers), with a restart safeguard.

    ``step(x, g)`` takes the current iterate x and its plain update g = G(x) (arrays of one shape)
    and returns the next iterate: g minus the combination of the last ``depth`` update differences
    that best cancels the residual f = g - x (a small least-squares problem). When a residual
    grows more than ``restart`` times (squared norm) over the previous one the history is dropped
    and the plain update g is taken, so a step that the extrapolation spoilt costs one iteration.
    """

    def __init__(self, depth: int, restart: float = 4.0):
        if depth < 1:
            raise ValueError(f"Anderson depth {depth}, expected >= 1")
        self.depth = int(depth)
        self.restart = float(restart)
        self.hist: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.restarts = 0

    def step(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        gv = np.array(g, dtype=np.float64).ravel()
        f = gv - np.asarray(x, dtype=np.float64).ravel()
        fn = float(f @ f)
        if not np.isfinite(fn):                     # nothing to extrapolate from
            self.hist.clear()
            return np.asarray(g)
        if self.hist and fn > self.restart * self.hist[-1][2]:
            self.hist.clear()
            self.restarts += 1
        self.hist.append((gv, f, fn))
        if len(self.hist) > self.depth + 1:
            self.hist.pop(0)
        if len(self.hist) < 2:
            return np.asarray(g)
        dF = np.stack([b[1] - a[1] for a, b in zip(self.hist[:-1], self.hist[1:])], 1)    # (d, m)
        dG = np.stack([b[0] - a[0] for a, b in zip(self.hist[:-1], self.hist[1:])], 1)
        gamma = np.linalg.lstsq(dF, f, rcond=None)[0]
        return (gv - dG @ gamma).reshape(np.shape(g))

"""What a completion returns (:class:`Completion`) and the pose/shape state it starts from or carries on (:class:`CompletionState`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scape_core.results import fit_status


@dataclass(frozen=True, eq=False)
class CompletionState:
    """Pose and shape of a completion (the optional ``init`` of the next one).

    part_rotations (L, 3, 3); shape (d,) PCA coefficients or None (template shape); translation
    (3,) m: the vertex mean of the mesh."""

    part_rotations: np.ndarray
    shape: np.ndarray | None
    translation: np.ndarray


@dataclass(frozen=True, eq=False)
class Completion:
    """The result of :func:`complete`.

    vertices (n, 3) m the completed mesh (the model template's topology); part_rotations
    (L, 3, 3); joint_twists (J, 3) rad; shape (d,) or None; translation (3,) m (vertex mean);
    diagnostics: dict (energies, residuals in mm, coverage, timings, warnings, low_confidence);
    log: one dict per iteration (iteration, stage, energy, marker/scan residual mm, seconds).
    ``converged``, ``status`` and ``message`` follow :mod:`scape_core.results`."""

    vertices: np.ndarray
    part_rotations: np.ndarray
    joint_twists: np.ndarray
    shape: np.ndarray | None
    translation: np.ndarray
    diagnostics: dict
    log: tuple = field(default_factory=tuple)

    @property
    def state(self) -> CompletionState:
        return CompletionState(self.part_rotations, self.shape, self.translation)

    @property
    def low_confidence(self) -> bool:
        return bool(self.diagnostics.get("low_confidence", False))

    @property
    def warnings(self) -> list[str]:
        return list(self.diagnostics.get("warnings", []))

    @property
    def converged(self) -> bool:
        """The alternation reached its tolerance (before the iteration cap)."""
        return bool(self.diagnostics.get("converged", False))

    @property
    def status(self) -> str:
        return fit_status(self.converged, self.low_confidence)

    @property
    def message(self) -> str:
        if self.low_confidence:
            return "low confidence: " + "; ".join(self.warnings)
        return "converged" if self.converged else "stopped at the iteration cap before reaching the tolerance"

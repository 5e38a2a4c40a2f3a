"""Shape completion: the full mesh, part rotations and shape of a person from markers and/or a
(partial) scan, by the SCAPE objective.
"""

from scape_core.completion.settings import (
    Alternation,
    CompletionSettings,
    Continuation,
    Correspondences,
    FreeSpace,
    Initialisation,
    PartHop,
    QualityChecks,
    Restarts,
    Retries,
    Weights,
)
from scape_core.completion.state import Completion, CompletionState
from scape_core.completion.marker_map import with_marker_map, marker_map_from_model
from scape_core.completion.objective import completion_objective
from scape_core.completion.search_settings import PoseSearchSettings
from scape_core.completion.free_space import FreeSpaceMap, FreeSpaceSettings
from scape_core.completion.complete import complete

__all__ = [
    "CompletionSettings",
    "Alternation",
    "Continuation",
    "Correspondences",
    "FreeSpace",
    "Initialisation",
    "PartHop",
    "QualityChecks",
    "Restarts",
    "Retries",
    "Weights",
    "Completion",
    "CompletionState",
    "with_marker_map",
    "marker_map_from_model",
    "completion_objective",
    "PoseSearchSettings",
    "FreeSpaceMap",
    "FreeSpaceSettings",
    "complete",
]

"""Shape completion: the full mesh, part rotations and shape of a person from markers and/or a
(partial) scan, by the SCAPE objective.
"""

import lazy_loader

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "settings": [
        "Alternation",
        "CompletionSettings",
        "Continuation",
        "Correspondences",
        "FreeSpace",
        "Initialisation",
        "PartHop",
        "QualityChecks",
        "Restarts",
        "Retries",
        "Weights",
    ],
    "state": ["Completion", "CompletionState"],
    "marker_map": ["with_marker_map", "marker_map_from_model", "read_marker_map"],
    "objective": ["completion_objective"],
    "search_settings": ["PoseSearchSettings"],
    "free_space": ["FreeSpaceMap", "FreeSpaceSettings"],
    "complete": ["complete"],
})

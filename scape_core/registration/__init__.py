"""From scans to registered meshes: the template from a scan, markers, Correlated Correspondence,
and the non-rigid registration of the template to every scan.

Build one :class:`PreparedTemplate` per template and pass it to every scan: it keeps the
per-template work (surface index, geodesic rows, CC nodes, proxy).
"""

import lazy_loader

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "template": ["TemplateResult", "build_template", "template_from_mesh", "template_from_scan"],
    "config": [
        "ArapPrior",
        "CCConfig",
        "CCInference",
        "CCPairwise",
        "CCSampling",
        "CCUnary",
        "DataTerm",
        "FitChecks",
        "InitialAlignment",
        "LevelSchedule",
        "PassSchedule",
        "RegistrationConfig",
        "RegistrationResult",
        "ScanPreparation",
    ],
    "prepared": ["PreparedTemplate", "bind_markers", "template_proxy"],
    "correspondence": ["CCResult", "correlated_correspondence"],
    "markers": ["MarkerPairs"],
    "scan_input": ["PreparedScan", "prepare_scan"],
    "nonrigid": ["register"],
    "pipeline": ["register_scan", "register_one_scan", "refine"],
})

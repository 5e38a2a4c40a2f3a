"""From scans to registered meshes: the template from a scan, markers, Correlated Correspondence,
and the non-rigid registration of the template to every scan.

Build one :class:`PreparedTemplate` per template and pass it to every scan: it keeps the
per-template work (surface index, geodesic rows, CC nodes, proxy).
"""

from scape_core.registration.template import TemplateResult, build_template, template_from_mesh, template_from_scan
from scape_core.registration.config import (
    ArapPrior,
    CCConfig,
    CCInference,
    CCPairwise,
    CCSampling,
    CCUnary,
    DataTerm,
    FitChecks,
    InitialAlignment,
    LevelSchedule,
    PassSchedule,
    RegistrationConfig,
    RegistrationResult,
    ScanPreparation,
)
from scape_core.registration.prepared import PreparedTemplate, bind_markers, template_proxy
from scape_core.registration.correspondence import CCResult, correlated_correspondence
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.scan_input import PreparedScan, prepare_scan, load_scan_file
from scape_core.registration.nonrigid import register
from scape_core.registration.pipeline import register_scan, register_one_scan, refine

__all__ = [
    "TemplateResult",
    "build_template",
    "template_from_mesh",
    "template_from_scan",
    "RegistrationConfig",
    "LevelSchedule",
    "DataTerm",
    "ScanPreparation",
    "InitialAlignment",
    "ArapPrior",
    "FitChecks",
    "PassSchedule",
    "RegistrationResult",
    "CCConfig",
    "CCSampling",
    "CCUnary",
    "CCPairwise",
    "CCInference",
    "CCResult",
    "correlated_correspondence",
    "PreparedTemplate",
    "template_proxy",
    "MarkerPairs",
    "bind_markers",
    "PreparedScan",
    "prepare_scan",
    "load_scan_file",
    "register",
    "register_scan",
    "register_one_scan",
    "refine",
]

"""From scans to registered meshes: the template from a scan, markers, Correlated Correspondence,
and the non-rigid registration of the template to every scan.
"""

from scape_core.registration.template import TemplateResult, build_template, template_from_mesh, template_from_scan
from scape_core.registration.config import RegistrationConfig, RegistrationResult
from scape_core.registration.correspondence import CCConfig, CCResult, correlated_correspondence
from scape_core.registration.markers import MarkerPairs, bind_markers
from scape_core.registration.scan_input import PreparedScan, prepare_scan, load_scan_file
from scape_core.registration.nonrigid import register
from scape_core.registration.pipeline import register_scan, register_one_scan, refine

__all__ = [
    "TemplateResult",
    "build_template",
    "template_from_mesh",
    "template_from_scan",
    "RegistrationConfig",
    "RegistrationResult",
    "CCConfig",
    "CCResult",
    "correlated_correspondence",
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

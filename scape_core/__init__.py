"""scape_core: the SCAPE method (Anguelov et al. 2005).

Works on any meshes and scans, real or simulated. This package never imports
``scape_sim`` and never receives ground truth (a test enforces the import rule).
"""

__version__ = "0.1.0"

"""scape_sim: the simulation testbed around the SCAPE method.

Ground-truth people (``subjects``, ``poses``, ``tissue``), the virtual scanner,
simulated markers, evaluation against truth, scenarios, reports and the ``scape`` CLI.
"""

__version__ = "0.1.0"

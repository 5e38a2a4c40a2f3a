"""The ``scape`` command line: every command module registers itself on the application.

Every command turns :class:`scape_core.errors.InputError` (and the config validation
errors, which subclass it) into a one-line ``error: ...`` message and exit code 2,
never a traceback (:mod:`scape_sim.commands.base`).
"""

from __future__ import annotations

from scape_sim.commands import (  # noqa: F401  (each registers its commands on import)
    subjects,
    checkset,
    heading,
    run,
    mocap,
    check,
    scan,
    pose_model,
    template,
    register,
    completion,
    animate,
)
from scape_sim.commands.base import app

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover - console entry point
    app()

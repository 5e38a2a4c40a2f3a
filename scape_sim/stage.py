"""What a scenario stage is: a named step with its configuration, inputs and context."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from scape_core.errors import InputError
from scape_sim.scenario import Scenario


@dataclass
class StageContext:
    """What a stage function gets: the scenario, its own folder, and its inputs' folders."""

    scenario: Scenario
    run_dir: Path
    stage_dir: Path
    inputs: dict[str, Path]
    seed: int

    def input(self, name: str) -> Path:
        if name not in self.inputs:
            raise InputError(f"stage needs the output of stage {name!r}, which is not enabled in the scenario")
        return self.inputs[name]


@dataclass(frozen=True)
class Stage:
    """A named step: ``run(ctx) -> metrics dict``; ``config(scn)`` is hashed into its key."""

    name: str
    run: Callable[[StageContext], dict]
    config: Callable[[Scenario], Any]
    enabled: Callable[[Scenario], bool]
    needs: tuple[str, ...] = ()

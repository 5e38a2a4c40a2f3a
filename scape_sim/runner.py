"""The scenario runner: enabled stages in order, each cached on disk, resumable.

Layout of a run folder ``DIR``::

    DIR/run.log                     log of every run into this folder
    DIR/stages/NAME/...             each stage's outputs
    DIR/stages/NAME/stage.json      written last (atomically): the stage's key, metrics, time
    DIR/metrics.json                every figure, software versions, seeds
    DIR/report.html, DIR/report/    the static report and its images (cached like the stages:
                                    DIR/report/images.json, scape_sim.report.ImageCache)

A stage is *done* when its ``stage.json`` exists and its key matches: the key hashes the
stage's configuration, the master seed, the keys of the stages it reads from and the
source code of the two packages (so a stage computed by other code is never reused). A done
stage is not redone; a stage that was interrupted (no ``stage.json``) or whose
configuration changed is cleared and rerun, and so is everything after it. Every file
is written atomically, so no half-written file is ever read back.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import platform
import shutil
import time
from pathlib import Path
from typing import Callable

from scape_core.errors import InputError
from scape_core.io.files import read_json, write_json
from scape_sim.oracle_compare import registered_vs_oracle
from scape_sim.scenario import Scenario
from scape_sim.stage import Stage, StageContext
from scape_sim.stages import STAGES

log = logging.getLogger(__name__)


def _key(stage: Stage, scn: Scenario, upstream: dict[str, str]) -> str:
    from scape_sim.config import to_dict

    payload = {"stage": stage.name, "config": to_dict(stage.config(scn)), "seed": scn.seed,
               "upstream": {k: upstream[k] for k in sorted(upstream)}, "format": 1, "code": code_hash()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """A hash of the source of scape_core and scape_sim: a stage computed by other code is
    not reused (the scanner rigs are hashed too, since stages read them)."""
    import scape_core
    import scape_sim
    from scape_sim.scanner.rig import RIGS_DIR

    h = hashlib.sha256()
    roots = [Path(scape_core.__file__).parent, Path(scape_sim.__file__).parent]
    files = sorted(f for r in roots for f in r.rglob("*.py")) + sorted(RIGS_DIR.glob("*.toml"))
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def software_versions() -> dict[str, str]:
    """Versions of Python and the libraries whose behaviour shapes the figures."""
    import importlib.metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("scape-testbed", "numpy", "scipy", "trimesh", "open3d", "mitsuba", "drjit", "embreex", "anny",
                "torch", "scikit-sparse"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def _attach_log(run_dir: Path) -> logging.Handler:
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run_dir / "run.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.INFO)
    logging.getLogger().addHandler(handler)
    if logging.getLogger().level > logging.INFO or logging.getLogger().level == logging.NOTSET:
        logging.getLogger().setLevel(logging.INFO)
    return handler


def run_scenario(scn: Scenario, out_dir: str | Path, force: bool = False,
                 on_stage: Callable[[str, str], None] | None = None) -> dict:
    """Run every enabled stage of ``scn`` into ``out_dir`` (resuming), then metrics and report.

    ``force`` reruns every stage. ``on_stage(name, state)`` is told 'cached', 'running' or
    'done' for each stage (the CLI shows it). Returns the metrics dict.
    """
    out_dir = Path(out_dir).resolve()
    handler = _attach_log(out_dir)
    try:
        log.info("scenario %s -> %s", scn.name, out_dir)
        keys: dict[str, str] = {}
        stage_metrics: dict[str, dict] = {}
        dirty = force
        t_run = time.time()
        for stage in STAGES:
            if not stage.enabled(scn):
                continue
            missing = [n for n in stage.needs if n not in keys]
            if missing:
                raise InputError(f"{scn.source or 'scenario'}: stage {stage.name!r} needs stage(s) "
                                 f"{', '.join(missing)}, which the scenario does not enable")
            key = _key(stage, scn, {n: keys[n] for n in stage.needs})
            sdir = out_dir / "stages" / stage.name
            marker = sdir / "stage.json"
            done = None
            if marker.exists() and not dirty:
                try:
                    done = read_json(marker)
                except InputError:
                    done = None
                if done is not None and done.get("key") != key:
                    done = None
            if done is not None:
                log.info("stage %s: cached (key %s)", stage.name, key)
                if on_stage:
                    on_stage(stage.name, "cached")
            else:
                dirty = True  # everything after a rerun stage reruns too
                if sdir.exists():
                    shutil.rmtree(sdir)
                sdir.mkdir(parents=True)
                if on_stage:
                    on_stage(stage.name, "running")
                log.info("stage %s: running", stage.name)
                t0 = time.time()
                ctx = StageContext(scn, out_dir, sdir, {n: out_dir / "stages" / n for n in keys},
                                   seed=_stage_seed(scn.seed, stage.name))
                metrics = stage.run(ctx)
                done = {"key": key, "stage": stage.name, "seconds": round(time.time() - t0, 3),
                        "peak_rss_mb": _peak_rss_mb(),
                        "metrics": metrics, "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                write_json(marker, done)
                done = read_json(marker)  # as a rerun reads it (key order, JSON types): one report for both
                log.info("stage %s: done in %.1f s", stage.name, done["seconds"])
                if on_stage:
                    on_stage(stage.name, "done")
            keys[stage.name] = key
            stage_metrics[stage.name] = {"seconds": done["seconds"], "peak_rss_mb": done.get("peak_rss_mb"),
                                         "metrics": done["metrics"]}
        metrics = {
            "scenario": scn.name, "scenario_file": scn.source, "seed": scn.seed,
            "config": scn.to_dict(), "versions": software_versions(), "stages": stage_metrics,
            "stage_seeds": {name: _stage_seed(scn.seed, name) for name in stage_metrics},
        }
        side_by_side = registered_vs_oracle(stage_metrics)
        if side_by_side:
            metrics["registered_vs_oracle"] = side_by_side
        write_json(out_dir / "metrics.json", metrics)
        from scape_sim.report import write_report

        t0 = time.time()
        write_report(scn, out_dir, metrics)
        log.info("report written in %.1f s; run took %.1f s", time.time() - t0, time.time() - t_run)
        return metrics
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()


def _peak_rss_mb() -> float:
    """The process's resident-memory high-water mark so far (MiB; Linux ru_maxrss is KiB)."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def _stage_seed(master: int, name: str) -> int:
    """A stage's own seed, derived from the master seed and the stage name (stable)."""
    h = hashlib.sha256(f"{master}:{name}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1

"""Scripted-expert demos in robosuite: `acot collect benchmark=sim collect.episodes_per_task=N output=<dir>`.

Writes `<output>/<task>.hdf5` (robomimic/LIBERO layout, successful episodes only) and, with `report=`, a JSON
report of per-task success rates. Cameras render at the benchmark's `spec.image_size` with its render profile,
the same settings `acot rollout` uses, so training and evaluation images match.
"""

from __future__ import annotations

import logging

from omegaconf import DictConfig

from acot.configs import from_dict
from acot.jsonio import write_json
from pipelines.common import dataset_spec, plain, required_path

log = logging.getLogger(__name__)


def collect_config(cfg: DictConfig):
    from acot.sim.collect import CollectConfig
    from acot.sim.render import RenderProfile

    if cfg.benchmark.get("sim") is None:
        raise ValueError(
            f"benchmark {cfg.benchmark.name!r} has no simulator section; collect runs on benchmark=sim"
        )
    spec = dataset_spec(cfg)
    sim = plain(cfg.benchmark.sim)
    h, w = spec.image_size
    render = from_dict(
        RenderProfile, {"image_height": h, "image_width": w, **sim.get("render", {})}, "benchmark.sim.render"
    )
    return from_dict(
        CollectConfig, {**plain(cfg.collect), "tasks": sim["tasks"], "render": render}, "collect"
    )


def main(cfg: DictConfig) -> None:
    from acot.sim.collect import collect

    output = required_path(cfg, "output", example="data/raw/sim")
    report = collect(collect_config(cfg), output)
    if cfg.get("report"):
        write_json(cfg.report, report)
    for task, r in report["tasks"].items():
        log.info(
            "%s: %d/%d successful (%.0f%%), mean length %.0f",
            task,
            r["successes"],
            r["episodes"],
            100 * r["success_rate"],
            r["mean_length"],
        )

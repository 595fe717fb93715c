"""Dataset QA gate: `acot validate dataset=<root> [report=<path.json>]`.

Prints one line per finding, writes the JSON report and, next to it, PNG curves and camera contact sheets of
the first `validate.visual_episodes` episodes. Exits non-zero when any error is found (warnings pass), which
is what stops `dvc repro` before `stats`.
"""

from __future__ import annotations

import logging

from omegaconf import DictConfig

from acot.data.qa import validate_dataset
from acot.data.qa_visual import write_visual_report
from acot.jsonio import write_json
from pipelines.common import dataset_spec, required_path

log = logging.getLogger(__name__)


def main(cfg: DictConfig) -> int:
    spec = dataset_spec(cfg)
    root = required_path(cfg, "dataset", exists=True, example="data/lerobot/sim")
    report = validate_dataset(root, spec)
    print(report.format_text())
    if cfg.get("report"):
        path = required_path(cfg, "report")
        write_json(path, report.to_dict())
        episodes = [e.episode for e in report.episodes[: cfg.validate.visual_episodes]]
        pngs = write_visual_report(root, spec, path.parent / "visual", episodes)
        log.info("QA report -> %s (+%d PNGs in %s)", path, len(pngs), path.parent / "visual")
    if not report.ok:
        print(f"acot validate: {len(report.errors)} error(s); fix them (see 'fix:' above) before training")
        return 1
    return 0

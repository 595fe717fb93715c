"""Convert raw HDF5 demos to a LeRobot v3 dataset: `acot convert benchmark=<b> input=<dir> output=<root>`."""

from __future__ import annotations

import logging

from omegaconf import DictConfig

from acot.configs import from_dict
from acot.data.convert import ConvertConfig, convert
from acot.jsonio import write_json
from pipelines.common import dataset_spec, plain, required_path

log = logging.getLogger(__name__)


def main(cfg: DictConfig) -> None:
    spec = dataset_spec(cfg)
    convert_cfg = from_dict(ConvertConfig, {"repo_id": cfg.repo_id, **plain(cfg.convert)}, "convert")
    source = required_path(cfg, "input", exists=True, example="data/raw/sim")
    output = required_path(cfg, "output", example="data/lerobot/sim")
    report = convert(source, output, spec, convert_cfg)
    if cfg.get("report"):
        write_json(cfg.report, report)
    log.info(
        "converted %d episodes (%d frames) from %d files -> %s",
        report["episodes"],
        report["frames"],
        report["files"],
        output,
    )

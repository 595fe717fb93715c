"""Parameter counts of the recipe's model under its freezing config, as JSON: `acot model-info [model=<preset>]
[model.<field>=...]` (the data-facing fields come from the benchmark, as in training)."""

from __future__ import annotations

import json

from omegaconf import DictConfig

from pipelines.common import dataset_spec, model_config


def main(cfg: DictConfig) -> None:
    from acot.model.info import model_info

    print(json.dumps(model_info(model_config(cfg, dataset_spec(cfg), None)), indent=2))

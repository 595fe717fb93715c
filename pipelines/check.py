"""Can this machine run an external benchmark's stages of the DAG: `acot check benchmark=<b> dataset=<LeRobot
root> check.eval=rollout|openloop output=metrics/<b>/check.json`.

External benchmarks (params.yaml `external`: LIBERO, a real robot) bring their own data, and LIBERO its own
simulator venv, so `dvc repro` cannot make them. The verdict is written to `output` and always exits 0:

    {"benchmark": ..., "available": true|false, "missing": [...all that is missing, each with its fix...],
     "missing_for": {"train": [...], "eval": [...]}, "eval": ..., "dataset": ..., "dataset_fingerprint": ...}

`train` is what validate, stats and train need (the dataset, `model.init`), `eval` what the evaluation needs on
top (LIBERO's simulator in its venv): a machine with the data but not the simulator trains, and evaluates
elsewhere. Every later stage runs through `acot gate --needs train|eval <check.json> ...`, which runs the stage
when nothing it needs is missing and otherwise writes placeholders saying why (pipelines/gate.py).

Paths are kept as given (relative to the project), so the verdict, a DVC dependency of every later stage, is the
same in another clone or a `dvc exp run` copy. The fingerprint (acot/data/fingerprint.py, the one training's
resume check uses: file names and sizes, the metadata's bytes) stands in for the dataset, which may be absent
and so cannot be a DVC dependency: adding, removing or resizing files, or editing the metadata, reruns the
chain; rewriting a data file in place at the same size does not
(`dvc repro -f ext_validate@<b>` then).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from acot.configs import from_dict
from acot.data.fingerprint import fingerprint
from acot.jsonio import write_json
from pipelines.common import plain, required_path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CheckConfig:
    eval: str = "rollout"  # rollout (closed loop: needs the simulator) | openloop (held-out episodes)
    import_timeout_s: float = 120.0  # importing the simulator in its venv (LIBERO's first import is slow)

    def __post_init__(self):
        if self.eval not in ("rollout", "openloop"):
            raise ValueError(f"check.eval={self.eval!r}: rollout (a simulator) or openloop (real-robot data)")
        if self.import_timeout_s <= 0:
            raise ValueError(f"check.import_timeout_s={self.import_timeout_s}: give a positive number of seconds")


def dataset_missing(root: Path) -> str | None:
    if not root.exists():
        return f"dataset {root} does not exist: put a LeRobot-format dataset of the benchmark there (docs/data.md)"
    if not (root / "meta" / "info.json").is_file():
        return f"dataset {root} is not a LeRobot dataset (no meta/info.json): convert it first (acot convert)"
    return None


def verdict(cfg: DictConfig) -> dict[str, Any]:
    from acot.eval.suites import simulator_missing

    benchmark = str(cfg.benchmark.name)
    check = from_dict(CheckConfig, plain(cfg.check), "check")
    root = required_path(cfg, "dataset", example=f"data/lerobot/{benchmark}")
    train = [m for m in [dataset_missing(root)] if m]
    init = cfg.model.get("init") if cfg.get("model") else None
    if init not in (None, "", "???") and not Path(str(init)).expanduser().exists():
        train.append(
            f"model.init={init} does not exist: the pi0.5 weights the recipe fine-tunes (docs/configuration.md)"
        )
    evaluation = []
    if check.eval == "rollout":
        why = simulator_missing(plain(cfg.rollout.env), check.import_timeout_s)
        if why:
            evaluation.append(f"closed-loop evaluation: {why}")
    return {
        "benchmark": benchmark,
        "available": not (train or evaluation),
        "missing": train + evaluation,
        "missing_for": {"train": train, "eval": train + evaluation},
        "eval": check.eval,
        "dataset": str(root),
        "dataset_fingerprint": fingerprint(root) if (root / "meta" / "info.json").is_file() else None,
    }


def main(cfg: DictConfig) -> int:
    output = required_path(cfg, "output", example=f"metrics/{cfg.benchmark.name}/check.json")
    result = verdict(cfg)
    write_json(output, result)
    if result["available"]:
        print(f"{result['benchmark']}: available ({result['eval']}); its stages run")
    else:
        reasons = "".join(f"\n  - {m}" for m in result["missing"])
        trains = "" if result["missing_for"]["train"] else " (it trains here; only the evaluation is skipped)"
        print(f"{result['benchmark']}: stages skipped{trains}, placeholders written until this is fixed:{reasons}")
    return 0

"""Compare runs of a benchmark, the terminal twin of the MLflow compare view:
`acot runs benchmark=<b> [filter="params.model.variant = 'iar'"] [sort="metrics.loss ASC"] [output=<x.md|x.csv>]`.

Lists the benchmark's MLflow runs of one stage (`runs.stage`, default train) with the params that differ
between them, their evaluation results (`eval/...`, logged onto a training run by `acot rollout` / `acot
openloop`), final losses and wall time. `filter` and `sort` are MLflow's search syntax
(https://mlflow.org/docs/latest/search-runs.html); `output=` writes the table as Markdown or CSV as well.
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from pipelines.tracking import tracking_config

log = logging.getLogger(__name__)

METRICS = ("loss", "action_flow", "ear_flow", "aux", "val/loss", "val/action_mse", "samples_per_s")


def comparison(runs):
    """The search_runs DataFrame -> the comparison table (a DataFrame): one row per run."""
    import pandas as pd

    if runs.empty:
        return pd.DataFrame()
    table = pd.DataFrame(
        {
            "run": runs["tags.mlflow.runName"].fillna("") if "tags.mlflow.runName" in runs else "",
            "id": runs["run_id"].str[:8],
            "status": runs["status"],
            "wall_s": ((runs["end_time"] - runs["start_time"]).dt.total_seconds()).round(0),
        }
    )
    if "tags.optuna.state" in runs:  # sweep trials (runs.stage=trial): COMPLETE / PRUNED / FAIL
        table["trial"] = runs["tags.optuna.trial"]
        table["state"] = runs["tags.optuna.state"]
    params = [c for c in runs.columns if c.startswith("params.")]
    differ = [c for c in params if runs[c].astype(str).nunique(dropna=False) > 1]
    for column in sorted(differ):
        table[column.removeprefix("params.")] = runs[column]
    evals = sorted(c for c in runs.columns if c.startswith("metrics.eval/") and c.endswith("success_rate"))
    evals += sorted(c for c in runs.columns if c.startswith("metrics.eval/") and c.endswith("/mse"))
    for column in evals + [f"metrics.{m}" for m in METRICS if f"metrics.{m}" in runs]:
        table[column.removeprefix("metrics.")] = runs[column].round(4)
    return table


def main(cfg: DictConfig) -> int:
    import mlflow

    tracking = tracking_config(cfg)
    settings = cfg.get("runs") or {}
    stage = settings.get("stage", "train")
    filters = [f"tags.stage = '{stage}'"] + ([str(cfg.filter)] if cfg.get("filter") else [])
    mlflow.set_tracking_uri(tracking.tracking_uri)
    if mlflow.get_experiment_by_name(tracking.experiment) is None:
        raise ValueError(
            f"no MLflow experiment {tracking.experiment!r} at {tracking.tracking_uri}; train first"
        )
    runs = mlflow.search_runs(
        experiment_names=[tracking.experiment],
        filter_string=" and ".join(filters),
        order_by=[str(cfg.sort)] if cfg.get("sort") else ["attributes.start_time DESC"],
        max_results=int(settings.get("max_results", 100)),
    )
    table = comparison(runs)
    if table.empty:
        print(f"no {stage} runs in {tracking.experiment} matching {' and '.join(filters)}")
        return 0
    markdown = table.to_markdown(index=False) if _has_tabulate() else table.to_string(index=False)
    print(markdown)
    if cfg.get("output"):
        out = Path(str(cfg.output))
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix == ".csv":
            table.to_csv(out, index=False)
        else:
            out.write_text(markdown + "\n")
        log.info("wrote %s (%d runs)", out, len(table))
    return 0


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True

"""A study's report, ``<study>/report/``: summary.md (every trial; with ``sweep.pool_over`` the trials pooled
over that parameter, also as pooled.json), best.yaml (what `acot train @best.yaml` takes), and Optuna's plots
as PNG: optimisation history, intermediate values, parameter importances, parallel coordinates, slices, and the
Pareto front of a multi-objective study."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import optuna
import yaml
from optuna.trial import FrozenTrial, TrialState

from acot.jsonio import write_json
from acot.sweep.config import SweepConfig
from acot.sweep.pooled import as_json, markdown, pools
from acot.sweep.space import decode
from acot.sweep.study import INTERRUPTED, INVALID, finished_chains

log = logging.getLogger(__name__)


def best_trials(study: optuna.Study) -> list[FrozenTrial]:
    """The best COMPLETE trial (single objective) or the Pareto front, best first by the first objective."""
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        return []
    if len(study.directions) == 1:
        return [study.best_trial]
    sign = 1 if study.directions[0] == optuna.study.StudyDirection.MINIMIZE else -1
    return sorted(study.best_trials, key=lambda t: sign * t.values[0])


def counts(study: optuna.Study) -> dict[str, int]:
    """States of each chain's last attempt (what the study's budget holds), invalid and interrupted apart."""
    out = {"complete": 0, "pruned": 0, "failed": 0, "invalid": 0, "interrupted": 0}
    for trial in finished_chains(study).values():
        reason = str(trial.user_attrs.get("fail_reason", ""))
        if trial.state == TrialState.COMPLETE:
            out["complete"] += 1
        elif trial.state == TrialState.PRUNED:
            out["pruned"] += 1
        elif reason.startswith(INVALID):
            out["invalid"] += 1
        elif reason.startswith(INTERRUPTED):
            out["interrupted"] += 1
        else:
            out["failed"] += 1
    return out


def write_report(
    study: optuna.Study, cfg: SweepConfig, out_dir: Path, best_config: Callable[[FrozenTrial], dict[str, Any]]
) -> dict[str, float]:
    """Write the report; -> the numbers the study's MLflow run keeps (counts, best values)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    best = best_trials(study)
    skipped = _plots(study, cfg, out_dir)
    best_yaml = out_dir / "best.yaml"
    if best:
        _write_best(best[0], study.study_name, cfg, best_yaml, best_config(best[0]))
    else:
        best_yaml.unlink(missing_ok=True)
    pooled: list[str] = []
    if cfg.pool_over is not None:
        found, left_out = pools(study, out_dir.parent, cfg.pool_over)
        pooled = markdown(found, left_out, cfg.pool_over)
        write_json(out_dir / "pooled.json", as_json(found, cfg.pool_over))
    (out_dir / "summary.md").write_text(_summary(study, cfg, best, skipped, pooled))
    summary: dict[str, float] = {f"trials/{k}": v for k, v in counts(study).items()}
    if best:
        for objective, value in zip(cfg.objectives, best[0].values):
            summary[f"best/{objective.metric}"] = value
        summary["best/trial"] = best[0].number
    return summary


def _write_best(trial: FrozenTrial, study: str, cfg: SweepConfig, path: Path, config: dict[str, Any]) -> None:
    values = ", ".join(f"{o.metric} = {v:.4g}" for o, v in zip(cfg.objectives, trial.values))
    header = (
        f"# The best trial of study {study}: trial {trial.number} ({values}).\n"
        "# Train it again as it is (plain config paths, as on the command line):\n"
        "#   acot train @best.yaml dataset=<LeRobot root> stats=<stats json> output=<run dir>\n"
    )
    path.write_text(header + yaml.safe_dump(config, sort_keys=False))


def _summary(
    study: optuna.Study, cfg: SweepConfig, best: list[FrozenTrial], skipped: list[str], pooled: list[str]
) -> str:
    names = [o.metric for o in cfg.objectives]
    c = counts(study)
    lines = [
        f"# Sweep {study.study_name}",
        "",
        f"Space `{cfg.space}`, sampler {cfg.sampler}, objectives "
        + ", ".join(f"{o.direction} `{o.metric}`" for o in cfg.objectives)
        + (f", pruner {cfg.pruner.kind} on `{cfg.pruner.metric}`" if cfg.pruner.kind != "none" else "")
        + ".",
        "",
        "Trials (the last attempt of each): " + ", ".join(f"{v} {k}" for k, v in c.items()) + ".",
        "",
    ]
    if best:
        title = (
            "Best trial" if len(best) == 1 else f"Pareto front ({len(best)} trials, best `{names[0]}` first)"
        )
        lines += [f"## {title}", ""]
        for trial in best:
            values = ", ".join(f"`{n}` = {v:.4g}" for n, v in zip(names, trial.values))
            params = ", ".join(f"`{k}={decode(v)}`" for k, v in trial.params.items())
            lines.append(f"- trial {trial.number}: {values}; {params}")
        lines += [
            "",
            "`best.yaml` holds the first one: `acot train @best.yaml dataset=... stats=... output=...`.",
            "",
        ]
    lines += [*pooled, "## All trials", ""]
    header = ["trial", "state", *cfg.params, *names, "minutes", "note"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for trial in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        # Optuna stores a pruned trial's last intermediate value as its value: the pruner's metric (signed for
        # the study's direction), not an objective. It goes to the note instead, in the metric's own sign.
        scored = trial.state != TrialState.PRUNED and trial.values and len(trial.values) == len(names)
        values = [f"{v:.4g}" for v in trial.values] if scored else [""] * len(names)
        minutes = f"{trial.duration.total_seconds() / 60:.1f}" if trial.duration else ""
        note = last_line(str(trial.user_attrs.get("fail_reason", ""))).replace("|", "/")[:200]
        if trial.state == TrialState.PRUNED:
            note = f"pruned at step {trial.user_attrs.get('pruned_at_step', trial.last_step)}"
            if trial.last_step is not None:
                value = trial.intermediate_values[trial.last_step] * cfg.prune_sign
                note += f" ({cfg.pruner.metric} {value:.4g})"
        attempt = trial.user_attrs.get("attempt", 1)
        label = f"{trial.number}" + (
            f" (attempt {attempt} of {trial.user_attrs.get('root')})" if attempt > 1 else ""
        )
        params = [str(decode(trial.params.get(p, ""))) for p in cfg.params]
        lines.append("| " + " | ".join([label, trial.state.name, *params, *values, minutes, note]) + " |")
    if skipped:
        lines += ["", "Plots not drawn: " + "; ".join(skipped) + "."]
    return "\n".join(lines) + "\n"


def _plots(study: optuna.Study, cfg: SweepConfig, out_dir: Path) -> list[str]:
    """Draw what the study's trials allow. -> why each plot that is not drawn was skipped."""
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as V

    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # "Study instance does not contain trials" per plot

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    multi = len(cfg.objectives) > 1
    first = cfg.objectives[0].metric

    def target(t: FrozenTrial) -> float:
        return t.values[0]

    plots: dict[str, Callable[[], Any]] = {
        "history": lambda: V.plot_optimization_history(
            study, target=target if multi else None, target_name=first
        ),
        "parallel_coordinate": lambda: V.plot_parallel_coordinate(
            study, target=target if multi else None, target_name=first
        ),
        "slice": lambda: V.plot_slice(study, target=target if multi else None, target_name=first),
    }
    if any(t.intermediate_values for t in study.get_trials(deepcopy=False)):
        plots["intermediate"] = lambda: V.plot_intermediate_values(study)
    varied = [p for p in cfg.params if len({str(t.params.get(p)) for t in complete}) > 1]
    if len(complete) >= 2 and varied:
        plots["importances"] = lambda: V.plot_param_importances(
            study, target=target if multi else None, target_name=first, params=varied
        )
    if multi and len(cfg.objectives) <= 3:
        plots["pareto"] = lambda: V.plot_pareto_front(study, target_names=[o.metric for o in cfg.objectives])
    skipped = []
    if not complete:
        skipped.append("no trial has completed yet")
        plots = {k: v for k, v in plots.items() if k == "intermediate"}
    elif "importances" not in plots:
        skipped.append("importances: needs two complete trials whose parameters differ")
    for name, draw in plots.items():
        path = out_dir / f"{name}.png"
        try:
            ax = draw()
            fig = (ax.flat[0] if hasattr(ax, "flat") else ax).get_figure()
            fig.set_size_inches(max(6.0, fig.get_size_inches()[0]), max(4.0, fig.get_size_inches()[1]))
            fig.savefig(path, dpi=100, bbox_inches="tight")
        except (ValueError, RuntimeError, ZeroDivisionError) as e:  # too few trials of the right kind
            skipped.append(f"{name}: {e}")
            path.unlink(missing_ok=True)
        finally:
            plt.close("all")
    optuna.logging.set_verbosity(verbosity)
    return skipped


def last_line(text: str) -> str:
    """The line of an error that says what went wrong: the last one, a traceback's exception."""
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""

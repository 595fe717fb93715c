"""What a pruner saved: a pruned study against the same trials run to the end.

    .venv/bin/python benchmarks/pruning_savings.py docs/experiments/studies/sim-pruning \
        docs/experiments/studies/sim-pruning-unpruned --cpus-per-trial 2 --output savings.json

The two studies ran the same grid (configs/sweep/pruning.yaml: same seed, same points) once under the pruner
and once with ``sweep.pruner.kind=none``. A grid trial is the same training in both up to the step the pruner
stopped it, so the second study's minutes for the trials the first one pruned are what those trials would
have cost, and its objectives say whether a pruned trial would have won. Trials are matched by their
parameters; each study is read from its directory (``study.journal``, live or archived by ``sweep.archive``).
Minutes are wall time from the journal (a trial's start to its end); CPU-minutes are those times the CPUs a
trial held (``ray.num_workers x ray.cpus_per_worker``, given here). Readings are in docs/experiments/sim-log.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acot.sweep.report import best_trials  # noqa: E402
from acot.sweep.study import finished_chains, open_storage  # noqa: E402

FINISHED = ("COMPLETE", "PRUNED")


def load_study(directory: Path):
    import optuna

    journal = directory / "study.journal"
    if not journal.is_file():
        raise SystemExit(f"{directory} holds no study.journal: give a study directory (sweeps/<study>/)")
    storage = open_storage(str(journal))
    (summary,) = optuna.get_all_study_summaries(storage)  # one study per directory
    return optuna.load_study(study_name=summary.study_name, storage=storage)


def _key(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True)


def _finished(study) -> dict[str, Any]:
    """params -> the last attempt of that grid point, where it completed or was pruned (as the report counts)."""
    chains = finished_chains(study).values()
    return {_key(t.params): t for t in chains if t.state.name in FINISHED and t.duration is not None}


def compare(pruned_study, full_study, cpus_per_trial: float) -> dict[str, Any]:
    pruned, full = _finished(pruned_study), _finished(full_study)
    missing = sorted(set(pruned) - set(full))
    if missing:
        raise SystemExit(f"the unpruned study lacks finished trials for {missing}: run it to the end first")
    sign = 1 if full_study.directions[0].name == "MAXIMIZE" else -1
    best = best_trials(full_study)[0].values[0]
    rows, spent, would_cost = [], 0.0, 0.0
    for key, trial in sorted(pruned.items(), key=lambda kv: kv[1].number):
        twin = full[key]
        minutes, full_minutes = trial.duration.total_seconds() / 60, twin.duration.total_seconds() / 60
        spent, would_cost = spent + minutes, would_cost + full_minutes
        row = {
            "params": trial.params,
            "state": trial.state.name,
            "pruned_at_step": trial.user_attrs.get("pruned_at_step"),
            "minutes": round(minutes, 2),
            "unpruned_state": twin.state.name,
            "unpruned_minutes": round(full_minutes, 2),
            "unpruned_objective": twin.values[0] if twin.values else None,
        }
        if trial.state.name == "PRUNED":
            row["would_have_won"] = row["unpruned_objective"] is not None and sign * twin.values[0] >= sign * best
        rows.append(row)
    saved = would_cost - spent
    return {
        "pruned_study": pruned_study.study_name,
        "unpruned_study": full_study.study_name,
        "objective_direction": full_study.directions[0].name.lower(),
        "best_unpruned_objective": best,
        "trials": rows,
        "pruned": sum(r["state"] == "PRUNED" for r in rows),
        "minutes": round(spent, 2),
        "unpruned_minutes": round(would_cost, 2),
        "minutes_saved": round(saved, 2),
        "fraction_saved": round(saved / would_cost, 4) if would_cost else 0.0,
        "cpus_per_trial": cpus_per_trial,
        "cpu_minutes_saved": round(saved * cpus_per_trial, 1),
        "pruned_winner": any(r.get("would_have_won") for r in rows),
    }


def table(result: dict[str, Any]) -> str:
    lines = [
        "| params | state | pruned at | minutes | run to the end: minutes | objective |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["trials"]:
        params = ", ".join(f"{k}={v}" for k, v in r["params"].items())
        at = r["pruned_at_step"] if r["state"] == "PRUNED" else ""
        objective = "" if r["unpruned_objective"] is None else f"{r['unpruned_objective']:.4f}"
        lines.append(f"| {params} | {r['state']} | {at} | {r['minutes']:.1f} | {r['unpruned_minutes']:.1f} | {objective} |")  # fmt: skip
    lines.append(
        f"\n{result['pruned']} pruned; {result['minutes']:.1f} min against {result['unpruned_minutes']:.1f} min run "
        f"to the end: {result['minutes_saved']:.1f} min saved ({result['fraction_saved']:.0%}), "
        f"{result['cpu_minutes_saved']:.0f} CPU-minutes at {result['cpus_per_trial']:g} CPUs per trial; "
        f"a pruned trial would {'' if result['pruned_winner'] else 'not '}have won."
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pruned", type=Path, help="the study directory run under the pruner")
    parser.add_argument("unpruned", type=Path, help="the same grid run with sweep.pruner.kind=none")
    parser.add_argument("--cpus-per-trial", type=float, required=True, help="ray.num_workers x cpus_per_worker")
    parser.add_argument("--output", type=Path, help="write the result as JSON here too")
    args = parser.parse_args(argv)
    if args.cpus_per_trial <= 0:
        parser.error("--cpus-per-trial must be > 0")
    result = compare(load_study(args.pruned), load_study(args.unpruned), args.cpus_per_trial)
    print(table(result))
    if args.output:
        args.output.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""benchmarks/pruning_savings.py on two journals written here: trials matched by parameters, the minutes saved,
and whether a pruned trial would have won."""

from __future__ import annotations

import datetime as dt
import importlib.util
import json
from pathlib import Path

import optuna
import pytest

module_spec = importlib.util.spec_from_file_location(
    "pruning_savings", Path(__file__).resolve().parents[2] / "benchmarks" / "pruning_savings.py"
)
pruning_savings = importlib.util.module_from_spec(module_spec)
module_spec.loader.exec_module(pruning_savings)

LR = optuna.distributions.CategoricalDistribution([1e-3, 1e-4, 1e-5])
T0 = dt.datetime(2026, 12, 24, 2, 0)


def _study(directory: Path, name: str, trials: list[tuple[float, str, float | None, float, int | None]]) -> None:
    """trials: (lr, state, objective, minutes, pruned_at_step), written in this order."""
    directory.mkdir()
    backend = optuna.storages.journal.JournalFileBackend(str(directory / "study.journal"))
    study = optuna.create_study(study_name=name, storage=optuna.storages.JournalStorage(backend), direction="maximize")
    start = T0
    for lr, state, objective, minutes, at in trials:
        end = start + dt.timedelta(minutes=minutes)
        study.add_trial(
            optuna.trial.FrozenTrial(
                number=0, trial_id=0, state=getattr(optuna.trial.TrialState, state), value=objective, values=None,
                datetime_start=start, datetime_complete=end, params={"train.optim.lr": lr},
                distributions={"train.optim.lr": LR}, user_attrs={} if at is None else {"pruned_at_step": at},
                system_attrs={}, intermediate_values={200: 0.5} if at else {},
            )
        )  # fmt: skip
        start = end


def test_minutes_saved_and_the_pruned_trials_objectives(tmp_path, capsys):
    _study(tmp_path / "pruned", "p", [(1e-3, "COMPLETE", 0.8, 10, None), (1e-4, "COMPLETE", 0.9, 10, None),
                                      (1e-5, "PRUNED", None, 3, 300)])  # fmt: skip
    _study(tmp_path / "full", "f", [(1e-3, "COMPLETE", 0.8, 11, None), (1e-4, "COMPLETE", 0.9, 9, None),
                                    (1e-5, "COMPLETE", 0.2, 12, None)])  # fmt: skip
    out = tmp_path / "savings.json"
    argv = [str(tmp_path / "pruned"), str(tmp_path / "full"), "--cpus-per-trial", "2", "--output", str(out)]
    assert pruning_savings.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["pruned"] == 1 and result["minutes"] == 23 and result["unpruned_minutes"] == 32
    assert result["minutes_saved"] == 9 and result["cpu_minutes_saved"] == 18
    assert result["fraction_saved"] == pytest.approx(9 / 32, abs=1e-4)
    (row,) = [r for r in result["trials"] if r["state"] == "PRUNED"]
    assert row["pruned_at_step"] == 300 and row["unpruned_objective"] == 0.2 and row["would_have_won"] is False
    assert result["best_unpruned_objective"] == 0.9 and result["pruned_winner"] is False
    assert "would not have won" in capsys.readouterr().out


def test_a_pruned_trial_that_would_have_won_is_said(tmp_path):
    _study(tmp_path / "pruned", "p", [(1e-3, "COMPLETE", 0.8, 10, None), (1e-4, "PRUNED", None, 2, 200)])
    _study(tmp_path / "full", "f", [(1e-3, "COMPLETE", 0.8, 10, None), (1e-4, "COMPLETE", 0.95, 10, None)])
    result = pruning_savings.compare(
        pruning_savings.load_study(tmp_path / "pruned"), pruning_savings.load_study(tmp_path / "full"), 1
    )
    assert result["pruned_winner"] is True and result["minutes_saved"] == 8


def test_unmatched_trials_and_a_directory_without_a_study_are_refused(tmp_path):
    _study(tmp_path / "pruned", "p", [(1e-5, "PRUNED", None, 2, 200)])
    _study(tmp_path / "full", "f", [(1e-3, "COMPLETE", 0.8, 10, None)])
    with pytest.raises(SystemExit, match="lacks finished trials.*1e-05"):
        pruning_savings.main([str(tmp_path / "pruned"), str(tmp_path / "full"), "--cpus-per-trial", "2"])
    with pytest.raises(SystemExit, match="no study.journal"):
        pruning_savings.main([str(tmp_path), str(tmp_path / "full"), "--cpus-per-trial", "2"])

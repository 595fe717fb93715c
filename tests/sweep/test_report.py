"""The report's trial table (no Ray): a pruned trial's row carries no objective value, and says where and at
what value of the pruner's metric it was stopped."""

from __future__ import annotations

import optuna
from optuna.distributions import CategoricalDistribution
from optuna.trial import TrialState, create_trial

from acot.configs import from_dict
from acot.sweep.config import SweepConfig
from acot.sweep.report import write_report

SPACE = {
    "sampler": "grid",
    "params": {"train.optim.lr": {"choices": [1e-3, 1e-5]}},
    "objectives": [{"metric": "eval/success_rate", "direction": "maximize"}],
    "pruner": {"kind": "median", "metric": "val/action_mse", "direction": "minimize"},
}
LR = {"train.optim.lr": CategoricalDistribution([1e-3, 1e-5])}


def test_a_pruned_trials_row_has_no_objective_and_names_the_pruning_value(tmp_path):
    cfg = from_dict(SweepConfig, SPACE, "sweep")
    assert cfg.prune_sign == -1.0  # a minimised metric in a maximised study is reported negated
    study = optuna.create_study(study_name="t", direction="maximize")
    study.add_trial(create_trial(params={"train.optim.lr": 1e-3}, distributions=LR, value=0.3667))
    # what Optuna keeps of a pruned trial: its last intermediate value (signed for the study) as its value
    study.add_trial(
        create_trial(
            params={"train.optim.lr": 1e-5}, distributions=LR, value=-1.943, state=TrialState.PRUNED,
            intermediate_values={100: -2.5, 200: -1.943}, user_attrs={"pruned_at_step": 200},
        )
    )  # fmt: skip
    write_report(study, cfg, tmp_path / "report", lambda t: {})
    rows = [line for line in (tmp_path / "report" / "summary.md").read_text().splitlines() if line.startswith("| ")]
    complete, pruned = rows[1], rows[2]
    assert complete.startswith("| 0 | COMPLETE | 0.001 | 0.3667 |")
    assert pruned.startswith("| 1 | PRUNED | 1e-05 |  |") and "-1.943" not in pruned
    assert pruned.endswith("| pruned at step 200 (val/action_mse 1.943) |")

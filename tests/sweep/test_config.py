"""The sweep's parts without Ray: its typed config and the shipped spaces, grid points, the study's resume
bookkeeping (interrupted and failed chains), pruners and the rank-0 pruning hook, each on a real journal file
and on a real PostgreSQL server (the storage of a sweep whose trials run on several machines)."""

from __future__ import annotations

import optuna
import pytest
from optuna.trial import TrialState

from acot.configs import from_dict
from acot.sweep import study as S
from acot.sweep.config import SweepConfig
from acot.sweep.pruning import OptunaPruning
from acot.sweep.space import grid_points, storable_params
from pipelines.cli import CONFIG_DIR, compose
from pipelines.common import plain

GRID = {
    "sampler": "grid",
    "params": {"model.variant": ["baseline", "ear"], "train.seed": {"choices": [0, 1, 2]}},
    "objectives": [{"metric": "eval/success_rate", "direction": "maximize"}],
}


def sweep(**over) -> SweepConfig:
    return from_dict(SweepConfig, {**GRID, **over}, "sweep")


@pytest.mark.parametrize("space", sorted(p.stem for p in (CONFIG_DIR / "sweep").glob("*.yaml")))
def test_every_shipped_space_composes_and_validates(space):
    cfg = compose([f"sweep={space}"])
    built = from_dict(SweepConfig, plain(cfg.sweep), "sweep")
    assert built.space == space and built.params
    assert built.study_name("sim") == f"sim-{space}"
    if built.sampler == "grid":
        assert grid_points(built)


def test_plain_paths_override_a_space():
    cfg = compose(["sweep=optim", "sweep.n_trials=3", "sweep.pruner.kind=hyperband", "sweep.parallel=2"])
    built = from_dict(SweepConfig, plain(cfg.sweep), "sweep")
    assert (built.n_trials, built.pruner.kind, built.parallel) == (3, "hyperband", 2)


def test_the_ablation_grid_is_the_issue_s_seed_plan():
    built = from_dict(SweepConfig, plain(compose(["sweep=ablation"]).sweep), "sweep")
    seeds = {}
    for point in grid_points(built):
        seeds.setdefault(point["model.variant"], []).append(point["train.seed"])
    assert {v: len(s) for v, s in seeds.items()} == {"baseline": 4, "ear_iar": 4, "ear": 2, "iar": 2}


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"params": {}}, "sweep.params is empty"),
        ({"params": {"train.optim.lr": {"choices": [1], "low": 0, "high": 1}}}, "not both"),
        ({"params": {"train.optim.lr": {"low": 1e-4, "high": 1e-2}}}, "continuous range"),
        ({"points": [{"model.variant": "iar", "train.seed": 0}]}, "outside sweep.params.model.variant"),
        ({"points": [{"model.variant": "ear"}]}, "no value for train.seed"),
        ({"sampler": "tpe"}, "needs sweep.n_trials"),
        ({"sampler": "tpe", "n_trials": 4, "points": [{}]}, "use it with sweep.sampler=grid"),
        (
            {"objectives": ["eval/success_rate", "-eval/policy_latency_ms/p50"], "pruner": {"kind": "median"}},
            "cannot prune multi-objective",
        ),
        ({"objectives": [{"metric": "success_rate"}]}, "needs its group"),
        ({"pruner": {"kind": "median", "metric": "loss"}}, "validation row"),
        ({"pruner": {"kind": "threshold"}}, "needs sweep.pruner.lower"),
        ({"pruner": {"kind": "fancy"}}, "sweep.pruner.kind='fancy'"),
    ],
)
def test_bad_spaces_say_how_to_fix_them(over, message):
    with pytest.raises(ValueError, match=message):
        sweep(**over)


def test_grid_points_product_and_listed_order():
    assert grid_points(sweep()) == [
        {"model.variant": v, "train.seed": s} for v in ("baseline", "ear") for s in (0, 1, 2)
    ]
    listed = [{"model.variant": "ear", "train.seed": 2}, {"model.variant": "baseline", "train.seed": 0}]
    assert grid_points(sweep(points=listed)) == listed
    ranged = sweep(params={"model.iar.kv_downsample_ratio": {"low": 1, "high": 8, "step": 3}})
    assert [p["model.iar.kv_downsample_ratio"] for p in grid_points(ranged)] == [1, 4, 7]


@pytest.fixture(params=["journal", "postgresql"])
def storage(request):
    """None (the study's journal file) or the URL of a fresh PostgreSQL database."""
    return None if request.param == "journal" else request.getfixturevalue("postgres")("optuna")


def _study(tmp_path, cfg):
    return S.load(cfg, "s", S.storage_url(cfg, tmp_path))


def test_recover_fails_stale_trials_and_queues_their_next_attempt(tmp_path, storage):
    cfg = sweep(storage=storage)
    study = _study(tmp_path, cfg)
    S.recover(study, cfg)  # a fresh grid study: every point queued, in order
    assert len(study.get_trials(states=(TrialState.WAITING,))) == 6
    trial = study.ask()
    trial.set_user_attr("root", trial.number)
    trial.suggest_categorical("model.variant", ["baseline", "ear"])
    trial.suggest_categorical("train.seed", [0, 1, 2])
    # the driver is killed here: the trial stays RUNNING in the journal; a rerun opens the same study
    again = _study(tmp_path, cfg)
    stale = S.recover(again, cfg)
    assert [t.number for t in stale] == [0]
    first = again.trials[0]
    assert first.state == TrialState.FAIL and first.user_attrs["fail_reason"].startswith("interrupted")
    retry = again.trials[-1]
    assert retry.state == TrialState.WAITING and S.trial_params(retry) == first.params
    assert retry.user_attrs == {"root": 0, "attempt": 2}
    assert S.budget_used(again) == 6  # the retry is the same chain: no point counted twice
    S.recover(again, cfg)  # nothing new on a second recovery
    assert len(again.trials) == 7


def test_a_grid_runs_only_its_budget_and_a_larger_one_adds_the_next_points(tmp_path, storage):
    study = _study(tmp_path, sweep(storage=storage, n_trials=2))
    S.recover(study, sweep(storage=storage, n_trials=2))
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert [S.trial_params(t) for t in waiting] == [{"model.variant": "baseline", "train.seed": s} for s in (0, 1)]
    S.recover(study, sweep(storage=storage, n_trials=4))  # the same command with a larger budget
    assert S.budget_used(study) == 4 and len(study.trials) == 4


def test_failed_chains_get_sweep_retries_more_attempts(tmp_path, storage):
    cfg = sweep(sampler="random", n_trials=2, retries=1, storage=storage)
    study = _study(tmp_path, cfg)
    failed = study.ask({"model.variant": optuna.distributions.CategoricalDistribution(["baseline", "ear"])})
    failed.set_user_attr("fail_reason", "RuntimeError: boom")
    study.tell(failed, state=TrialState.FAIL)
    assert S.queue_next_attempt(study, S.chains(study)[0], cfg)
    second = study.ask()
    second.set_user_attr("fail_reason", "RuntimeError: boom again")
    study.tell(second, state=TrialState.FAIL)
    assert second.user_attrs["attempt"] == 2 and second.user_attrs["root"] == 0
    assert not S.queue_next_attempt(study, S.chains(study)[0], cfg)  # one retry allowed, used
    invalid = study.ask()
    invalid.set_user_attr("fail_reason", "invalid: no")
    study.tell(invalid, state=TrialState.FAIL)
    assert not S.queue_next_attempt(study, S.chains(study)[invalid.number], cfg)  # never retried


def test_a_rerun_with_other_experiment_settings_is_refused(tmp_path, storage):
    study = _study(tmp_path, sweep(storage=storage))
    S.check_same_experiment(study, {"overrides": ["train.steps=10"]})
    S.check_same_experiment(study, {"overrides": ["train.steps=10"]})
    with pytest.raises(ValueError, match="different overrides.*sweep.study=<name>"):
        S.check_same_experiment(study, {"overrides": ["train.steps=20"]})


def test_relative_sqlite_storage_is_refused(tmp_path):
    with pytest.raises(ValueError, match="four slashes"):
        S.storage_url(sweep(storage="sqlite:///optuna.db"), tmp_path)
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert S.storage_url(sweep(storage=url), tmp_path) == url
    study = S.load(sweep(storage=url), "rdb", url)  # an RDB study is created and reopened like a journal one
    assert optuna.load_study(study_name="rdb", storage=url).study_name == study.study_name


@pytest.mark.parametrize("kind", ["none", "median", "percentile", "successive_halving", "hyperband", "patient"])
def test_every_pruner_kind_builds(kind):
    assert isinstance(S.build_pruner(sweep(pruner={"kind": kind}).pruner), optuna.pruners.BasePruner)


def test_the_pruning_hook_reports_to_the_study_in_its_direction(tmp_path, storage):
    """A loss under a success objective is reported negated; the threshold is given in the loss's own sign."""
    cfg = sweep(pruner={"kind": "threshold", "metric": "val/loss", "direction": "minimize", "upper": 2.0},
                storage=storage)  # fmt: skip
    study = _study(tmp_path, cfg)
    trial = study.ask()
    hook = OptunaPruning(S.storage_url(cfg, tmp_path), "s", trial._trial_id, cfg.pruner, cfg.prune_sign)
    assert cfg.prune_sign == -1.0
    assert hook(1, {"val/loss": 1.5}) is False
    assert hook(2, {"val/loss": 2.5}) is True
    assert study.trials[0].intermediate_values == {1: -1.5, 2: -2.5}
    assert hook(3, {"val/loss": float("nan")}) is True
    with pytest.raises(ValueError, match="not in the validation row"):
        hook(4, {"val/action_mse": 1.0})


def test_a_driver_lock_is_released_with_its_process(tmp_path):
    with S.driver_lock(tmp_path):
        assert "pid" in (tmp_path / S.LOCK).read_text()
    with S.driver_lock(tmp_path):  # released: taken again
        pass


def test_storable_params_round_trip_list_values():
    from acot.sweep.space import decode

    stored = storable_params({"model.ear.width": [8, 8], "x": 1})
    assert stored == {"model.ear.width": "[8, 8]", "x": 1}
    assert decode(stored["model.ear.width"]) == [8, 8]


def test_acot_sweep_refuses_per_trial_keys_and_names_the_spaces(capsys):
    from pipelines.cli import main

    assert main(["sweep"]) == 2
    assert "pick a search space: sweep=<name>" in capsys.readouterr().err
    assert main(["sweep", "sweep=smoke", "output=/tmp/x"]) == 2
    assert "sets output= for every trial" in capsys.readouterr().err


def test_rdb_passwords_never_reach_logs_or_mlflow():
    from pipelines.sweep import redact

    assert redact("postgresql://optuna:s3cr3t@db:5432/optuna") == "postgresql://optuna:***@db:5432/optuna"
    assert redact("sweep.storage=postgresql://u:p@h/d") == "sweep.storage=postgresql://u:***@h/d"
    assert redact("/abs/sweeps/s/study.journal") == "/abs/sweeps/s/study.journal"
    assert redact("sqlite:////abs/optuna.db") == "sqlite:////abs/optuna.db"

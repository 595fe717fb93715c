"""`acot train` and `acot openloop` end to end against a real `mlflow server` on loopback: outputs, metrics,
params, artifacts, the experiment per benchmark, the pipeline's parent run, the model registry, evaluation
results on the training run, and serving a registered policy."""

from __future__ import annotations

import json
import time

import pytest

from acot.train.tracking import check_tracking_uri
from pipelines.cli import main as acot
from tests.conftest import free_port


def test_unreachable_server_fails_fast():
    start = time.time()
    with pytest.raises(ValueError, match="unreachable.*mlflow server"):
        check_tracking_uri(f"http://127.0.0.1:{free_port()}", timeout_s=2)
    assert time.time() - start < 5
    with pytest.raises(ValueError, match="absolute"):
        check_tracking_uri("sqlite:///relative/mlflow.db")


def test_acot_train_records_one_mlflow_run(mlflow_server, dataset, tmp_path, monkeypatch):
    from mlflow import MlflowClient

    monkeypatch.setenv("ACOT_MODEL_CACHE", str(tmp_path / "models"))
    root, stats = dataset
    run = tmp_path / "run"
    overrides = [
        f"dataset={root}",
        f"stats={stats}",
        f"output={run}",
        "model=tiny",
        "train.steps=4",
        "ray.num_workers=1",
        f"report={tmp_path / 'metrics' / 'train.json'}",
        f"mlflow.tracking_uri={mlflow_server}",
        "mlflow.parent=dvc",
        "mlflow.system_metrics=0.5",
        "model.action_dim=7",
        "model.state_dim=8",
        "model.state_mode=continuous",
        "model.max_token_len=48",
        "model.conditioning.kind=none",  # sim's environment-state conditioning: the tiny fixture dataset has none
        "benchmark.spec.chunk.action_horizon=6",
        "benchmark.spec.chunk.ref_horizon=4",
        "train.global_batch_size=4",
        "train.micro_batch_size=2",
        "train.log_every=1",
        "train.eval_every=2",
        "train.checkpoint.every=2",
        "train.data.loader_workers=0",
        "train.data.val_fraction=0.25",
        "train.data.val_samples=4",
        "train.optim.warmup_steps=1",
        "train.noise_draws=2",
    ]
    assert acot(["train", *overrides]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["final_step"] == 4 and metrics["resumes"] == 0 and metrics["samples_per_s"] > 0
    assert json.loads((tmp_path / "metrics" / "train.json").read_text()) == metrics
    assert {"model.safetensors", "config.json", "norm_stats.json"} <= {
        p.name for p in (run / "policy").iterdir()
    }

    client = MlflowClient(mlflow_server)
    experiment = client.get_experiment_by_name("acot/sim")  # one experiment per benchmark
    runs = client.search_runs([experiment.experiment_id], filter_string="tags.stage = 'train'")
    (mlrun,) = runs
    assert mlrun.info.status == "FINISHED" and mlrun.info.run_id == metrics["mlflow_run_id"]
    assert mlrun.data.params["train.steps"] == "4" and mlrun.data.params["model.preset"] == "tiny"
    assert mlrun.data.params["train.optim.lr"] == "0.001"  # the effective value (the recipe's), never ???
    tags = mlrun.data.tags
    assert (tags["benchmark"], tags["recipe"], tags["model_preset"], tags["variant"]) == (
        "sim",
        "sim",
        "tiny",
        "ear_iar",
    )
    assert len(tags["git_commit"]) >= 7 and tags["git_dirty"] in ("true", "false")
    (parent,) = client.search_runs([experiment.experiment_id], filter_string="tags.stage = 'pipeline'")
    assert tags["mlflow.parentRunId"] == parent.info.run_id
    assert any(k.startswith("system/cpu_utilization") for k in mlrun.data.metrics)  # MLflow's system metrics
    (version,) = client.search_model_versions("name = 'acot-sim'")
    assert version.run_id == mlrun.info.run_id and len(version.tags["sha256"]) == 64
    expected = {
        "loss",
        "action_flow",
        "ear_flow",
        "grad_norm",
        "lr",
        "samples_per_s",
        "step_time_s",
        "val/loss",
        "val/action_mse",
        "val/gripper_accuracy",
        "val/action_magnitude",
    }
    assert expected <= mlrun.data.metrics.keys()
    assert [m.step for m in client.get_metric_history(mlrun.info.run_id, "loss")] == [1, 2, 3, 4]
    artifacts = {a.path for a in client.list_artifacts(mlrun.info.run_id)}
    assert {"config.yaml", "loss_curves.png", "metrics.json", "policy"} <= artifacts
    assert "policy/model.safetensors" in {a.path for a in client.list_artifacts(mlrun.info.run_id, "policy")}

    # The same command again resumes the finished run: no new MLflow run, no new steps, no new version.
    assert acot(["train", *overrides]) == 0
    assert len(client.search_runs([experiment.experiment_id], filter_string="tags.stage = 'train'")) == 1
    assert json.loads((run / "metrics.json").read_text())["resumes"] == 1
    assert len(client.search_model_versions("name = 'acot-sim'")) == 1

    # Evaluating the registered policy puts its results onto the training run and its model version, and
    # nests the evaluation's own run under the same pipeline run.
    evaluation = [
        "benchmark.spec.chunk.action_horizon=6",
        "benchmark.spec.chunk.ref_horizon=4",
        f"mlflow.tracking_uri={mlflow_server}",
        "mlflow.parent=dvc",
        f"dataset={root}",
        "policy=models:/acot-sim/1",
        f"output={tmp_path / 'openloop.json'}",
        "openloop.stride=10",
        "train.data.val_fraction=0.25",
    ]
    assert acot(["openloop", *evaluation]) == 0
    mse = json.loads((tmp_path / "openloop.json").read_text())["mse"]
    trained = client.get_run(mlrun.info.run_id)
    assert trained.data.metrics["eval/sim/openloop/mse"] == pytest.approx(mse)
    assert client.get_model_version("acot-sim", "1").tags["eval/sim/openloop/mse"] == f"{mse:.6g}"
    (evaluated,) = client.search_runs([experiment.experiment_id], filter_string="tags.stage = 'openloop'")
    assert evaluated.data.tags["training_run_id"] == mlrun.info.run_id
    assert evaluated.data.tags["mlflow.parentRunId"] == parent.info.run_id

    # `acot serve policy=models:/...` serves the registered weights: the same digest as the run's policy
    from pipelines.cli import compose
    from pipelines.common import weights_digest
    from pipelines.serve import build_server

    cfg = compose([*evaluation[:3], "policy=models:/acot-sim/1"])
    from acot.serve.protocol import unpackb

    server = build_server(cfg)
    served = unpackb(server._metadata)["policy_sha256"]
    assert served == weights_digest(run / "policy") == version.tags["sha256"]

    # `acot runs`: the comparison table of the benchmark's training runs, with their evaluation results
    import pandas as pd

    assert acot(["runs", f"mlflow.tracking_uri={mlflow_server}", f"output={tmp_path / 'runs.csv'}"]) == 0
    table = pd.read_csv(tmp_path / "runs.csv", dtype={"id": str})  # an id like 14757e63 is text
    assert len(table) == 1 and table["id"][0] == mlrun.info.run_id[:8]
    assert table["eval/sim/openloop/mse"][0] == pytest.approx(mse, abs=1e-4)
    assert acot(["runs", f"mlflow.tracking_uri={mlflow_server}", "filter=params.train.steps = '99'"]) == 0


def test_acot_train_reports_user_errors_before_starting_ray(dataset, tmp_path, capsys):
    root, stats = dataset
    assert acot(["train", f"stats={stats}", f"output={tmp_path}"]) == 2
    assert "missing `dataset=`" in capsys.readouterr().err
    common = [
        f"dataset={root}",
        f"stats={stats}",
        f"output={tmp_path}",
        "model=tiny",
        "model.conditioning.kind=none",
    ]
    assert acot(["train", *common, "train.global_batch_size=5", "ray.num_workers=2"]) == 2
    assert "not divisible by ray.num_workers=2" in capsys.readouterr().err
    assert acot(["train", *common, "mlflow.tracking_uri=sqlite:////nonexistent/x.db"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert acot(["train", *common, "+train.stepz=3"]) == 2
    assert "Did you mean 'steps'" in capsys.readouterr().err
    # sim trains with model.conditioning; this dataset has no environment state
    assert acot(["train", *common[:-1]]) == 2
    assert "lacks: re-collect/convert" in capsys.readouterr().err


@pytest.mark.slow  # a server of its own and its schema migrations on PostgreSQL (~1 min)
def test_a_tracking_server_on_postgresql(mlflow_server_postgres, tmp_path):
    """The team setup of infra/mlflow: `mlflow server` on a PostgreSQL backend store. Runs, their nesting under
    a pipeline run, artifacts and tag searches behave as on sqlite."""
    from mlflow import MlflowClient

    from acot.train import tracking as T

    uri = mlflow_server_postgres
    check_tracking_uri(uri)
    parent = T.pipeline_run(uri, "acot/sim", "k1", "pipeline sim", {"benchmark": "sim"})
    assert T.pipeline_run(uri, "acot/sim", "k1", "pipeline sim", {"benchmark": "sim"}) == parent  # found again
    run_id = T.start_run(uri, "acot/sim", tmp_path, "train", {"train": {"steps": 4}}, {"stage": "train"}, parent)
    client = MlflowClient(uri)
    client.log_metric(run_id, "loss", 1.25, step=4)
    (tmp_path / "metrics.json").write_text('{"final_step": 4}')
    T.finish_run(uri, run_id, [(None, tmp_path / "metrics.json")])
    (found,) = client.search_runs(
        [client.get_experiment_by_name("acot/sim").experiment_id], "tags.stage = 'train' and metrics.loss < 2"
    )
    assert found.info.run_id == run_id and found.info.status == "FINISHED"
    assert found.data.params["train.steps"] == "4" and found.data.tags["mlflow.parentRunId"] == parent
    assert [a.path for a in client.list_artifacts(run_id)] == ["metrics.json"]
    # a resumed run (same run directory) continues the same MLflow run
    assert T.start_run(uri, "acot/sim", tmp_path, "train", {"train": {"steps": 4}}, {"stage": "train"}) == run_id

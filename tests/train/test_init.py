"""pi0.5 initialisation in training: `acot train model.init=<LeRobot pi05 safetensors>` loads the checkpoint
before the first step, records the mapping report, and refuses a frozen LLM without it."""

from __future__ import annotations

import json

import mlflow
import pytest
import torch
from safetensors.torch import load_file, save_file

from acot.data.stats import load_stats
from pipelines.cli import compose, main
from pipelines.common import dataset_spec, model_config
from tests.conftest import TINY_TRAIN
from tests.model.test_weights import lerobot_pi05_state

DATA = [*TINY_TRAIN, "train.steps=2"]
FROZEN = ["model.freeze.llm=true", "model.freeze.embedder=true"]


def _overrides(dataset, tmp_path, *extra):
    root, stats = dataset
    return [
        *DATA,
        f"dataset={root}",
        f"stats={stats}",
        f"output={tmp_path / 'run'}",
        f"mlflow.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}",
        *extra,
    ]


def test_a_frozen_llm_without_init_is_refused(dataset, tmp_path, capsys):
    assert main(["train", *_overrides(dataset, tmp_path, *FROZEN)]) == 2
    err = capsys.readouterr().err
    assert "model.init is not set" in err and "model.freeze.llm=false" in err
    assert not (tmp_path / "run").exists()  # refused before anything was written or Ray started
    assert main(["train", *_overrides(dataset, tmp_path, *FROZEN, f"model.init={tmp_path / 'nope'}")]) == 2
    assert "no pi0.5 checkpoint there" in capsys.readouterr().err


@pytest.mark.timeout(600)
def test_train_starts_from_the_pi05_checkpoint(dataset, tmp_path):
    root, stats = dataset
    overrides = _overrides(dataset, tmp_path, *FROZEN)
    cfg = compose(overrides)
    model = model_config(cfg, dataset_spec(cfg), len(load_stats(stats)["state"]["mean"]))
    ckpt = lerobot_pi05_state(model)
    save_file(ckpt, str(tmp_path / "pi05.safetensors"))

    assert main(["train", *overrides, f"model.init={tmp_path / 'pi05.safetensors'}"]) == 0
    run = tmp_path / "run"
    metrics = json.loads((run / "metrics.json").read_text())
    counts = metrics["init"]["counts"]
    assert counts["loaded"] > 0 and counts["new"] > 0
    assert counts["missing"] == counts["unexpected"] == counts["mismatched"] == 0
    report = json.loads((run / "init_report.json").read_text())
    assert "decoder.experts.llm.layers.0.self_attn.q_proj.weight" in report["loaded"]
    assert any(name.startswith("guidance.") for name in report["new"])
    # the frozen LLM is exported as the checkpoint wrote it (its EMA of constant weights is those weights)
    policy = load_file(str(run / "policy" / "model.safetensors"))
    key = "paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight"
    torch.testing.assert_close(
        policy["decoder.experts.llm.layers.0.self_attn.q_proj.weight"], ckpt["model." + key]
    )
    # the mapping report is in the MLflow run as well: counts as metrics, the full report as an artifact
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    mlflow_run = client.get_run(metrics["mlflow_run_id"])
    assert mlflow_run.data.metrics["init/loaded"] == counts["loaded"]
    assert "init_report.json" in [a.path for a in client.list_artifacts(mlflow_run.info.run_id)]

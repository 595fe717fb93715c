"""pi0.5 initialisation in training: `acot train model.init=<LeRobot pi05 safetensors>` loads the checkpoint
before the first step, records the mapping report, and refuses a frozen LLM without it."""

from __future__ import annotations

import dataclasses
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


def test_the_loop_starts_from_the_pi05_checkpoint(make_job, tmp_path):
    """The loop, in this process: model.init is loaded before the first step, its report written, and a frozen
    LLM trains on as the checkpoint wrote it; a resumed run restores its own weights instead."""
    from acot.train.checkpoint import checkpoint_dirs
    from acot.train.loop import Dist, train
    from acot.train.resume import INIT_REPORT

    job = make_job(tmp_path / "run", steps=3, eval_every=3, checkpoint={"every": 3, "keep_last": 1})
    ckpt = lerobot_pi05_state(job.model)
    save_file(ckpt, str(tmp_path / "pi05.safetensors"))
    frozen = dataclasses.replace(job.model.freeze, llm=True, embedder=True)
    model = dataclasses.replace(job.model, init=str(tmp_path / "pi05.safetensors"), freeze=frozen)
    job = dataclasses.replace(job, model=model)

    result = train(job, Dist())
    counts = result["init"]
    assert counts["loaded"] > 0 and counts["new"] > 0
    assert counts["missing"] == counts["unexpected"] == counts["mismatched"] == 0
    report = json.loads((tmp_path / "run" / INIT_REPORT).read_text())
    assert "decoder.experts.llm.layers.0.self_attn.q_proj.weight" in report["loaded"]
    assert any(name.startswith("guidance.") for name in report["new"])
    (last,) = checkpoint_dirs(tmp_path / "run" / "checkpoints")
    weights = load_file(str(last / "model.safetensors"))
    key = "paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight"
    torch.testing.assert_close(
        weights["decoder.experts.llm.layers.0.self_attn.q_proj.weight"], ckpt["model." + key]
    )
    (tmp_path / "run" / INIT_REPORT).unlink()
    assert train(job, Dist())["steps_this_attempt"] == 0 and not (tmp_path / "run" / INIT_REPORT).exists()


@pytest.mark.slow  # a whole `acot train` on a local Ray (~45 s); the loop's part runs in CI above
@pytest.mark.timeout(600)
def test_acot_train_model_init_reaches_the_run_and_its_mlflow_record(dataset, tmp_path):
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
    assert counts["loaded"] > 0 and counts["missing"] == counts["mismatched"] == 0
    assert (run / "init_report.json").is_file()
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

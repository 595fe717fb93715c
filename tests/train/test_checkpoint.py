"""Checkpoints: round trip to identical outputs, export, keep-last-k, atomicity, config guard."""

from __future__ import annotations

import json

import pytest
import torch

from acot.model.policy import ACoTPolicy
from acot.model.weights import load_policy, save_policy
from acot.train.checkpoint import checkpoint_dirs, export_weights, latest_checkpoint
from acot.train.loop import Dist, build_data, build_state, train
from acot.train.validation import fixed_draw_loss


@pytest.fixture(scope="module")
def trained(tmp_path_factory, make_job):
    run = tmp_path_factory.mktemp("run")
    job = make_job(run, steps=4, checkpoint={"every": 1, "keep_last": 2}, eval_every=100)
    train(job, Dist())
    return job


def _outputs(policy, batch):
    torch.manual_seed(0)
    policy.eval()
    with torch.no_grad():
        loss = fixed_draw_loss(policy, batch)["loss"]
        sampled = policy.sample_actions(
            batch["obs"], 3, 3, noise=batch["noise"], coarse_noise=batch["coarse_noise"]
        )
    return loss, sampled["actions"]


def test_keep_last_k_and_atomic_directories(trained):
    ckpts = checkpoint_dirs(trained.run_dir / "checkpoints")
    assert [p.name for p in ckpts] == ["step_000003", "step_000004"]
    (trained.run_dir / "checkpoints" / "step_000009.tmp").mkdir()  # a crash mid-write
    assert latest_checkpoint(trained.run_dir / "checkpoints").name == "step_000004"
    state = json.loads((ckpts[-1] / "state.json").read_text())
    assert state["step"] == 4 and state["config"]["train"]["steps"] == 4
    assert state["scheduler"]["last_epoch"] == 4
    names = {p.name for p in ckpts[-1].iterdir()}
    assert {"model.safetensors", "ema.safetensors", "optimizer.safetensors", "rng_rank0.safetensors"} <= names
    assert not any(n.endswith((".pt", ".pkl", ".bin")) for n in names)  # nothing pickled


def test_round_trip_restores_identical_state(trained):
    resumed, counters = build_state(trained, Dist())  # finds step_000004 and loads it
    assert resumed.step == 4 and counters["resumes"] == 1
    fresh, _ = build_state(
        type(trained)(**{**trained.__dict__, "run_dir": trained.run_dir / "nothing"}), Dist()
    )
    assert fresh.step == 0
    _, val = build_data(trained, Dist(), trained.train.batch_layout(1), 0)
    batch = val[0]
    # Weights, EMA and AdamW moments come back exactly: the outputs of the live model after the same update.
    ckpt = latest_checkpoint(trained.run_dir / "checkpoints")
    from safetensors.torch import load_file

    live = load_file(ckpt / "model.safetensors")
    for name, value in resumed.policy.state_dict().items():
        torch.testing.assert_close(value, live[name], rtol=0, atol=0)
    assert any(not torch.equal(v, live[n]) for n, v in fresh.policy.state_dict().items())
    ema = load_file(ckpt / "ema.safetensors")
    for name, value in resumed.ema.shadow.items():
        torch.testing.assert_close(value, ema[name], rtol=0, atol=0)
    moments = resumed.optimizer.state_dict()["state"]
    assert len(moments) == len([p for p in resumed.policy.parameters() if p.requires_grad])
    assert all(float(m["step"]) == 4 for m in moments.values())
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(resumed.scheduler.get_last_lr()[0])
    loss_a, act_a = _outputs(resumed.policy, batch)
    reloaded, _ = build_state(trained, Dist())
    loss_b, act_b = _outputs(reloaded.policy, batch)
    torch.testing.assert_close(loss_a, loss_b, rtol=0, atol=0)
    torch.testing.assert_close(act_a, act_b, rtol=0, atol=0)


def test_exported_policy_is_the_ema_and_loads_to_identical_outputs(trained, tmp_path):
    ckpt = latest_checkpoint(trained.run_dir / "checkpoints")
    weights = export_weights(ckpt)
    state, _ = build_state(trained, Dist())
    for name, value in state.ema.shadow.items():
        torch.testing.assert_close(weights[name], value)
    policy = ACoTPolicy(trained.model)
    policy.load_state_dict(weights)
    save_policy(tmp_path / "policy", policy, trained.model, trained.norm_stats)
    loaded, cfg, stats = load_policy(tmp_path / "policy")
    assert cfg == trained.model and stats.keys() == trained.norm_stats.keys()
    _, val = build_data(trained, Dist(), trained.train.batch_layout(1), 0)
    for a, b in zip(_outputs(policy, val[0]), _outputs(loaded, val[0])):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_resume_refuses_a_different_configuration(trained):
    changed = type(trained)(
        **{**trained.__dict__, "train": trained.train.__class__(**{**trained.train.__dict__, "seed": 5})}
    )
    with pytest.raises(ValueError, match="different configuration.*seed"):
        build_state(changed, Dist())


def test_a_changed_configuration_restarts_the_run_where_asked(trained, tmp_path):
    """train.checkpoint.on_mismatch=restart (the DVC stage's): another config's checkpoints, history and MLflow
    record are cleared so the run starts afresh, and so are a finished run's (DVC asks again only when an input
    changed, the code included); an unfinished run of the same config is resumed; refuse stays the default."""
    import dataclasses
    import shutil

    from acot.train.checkpoint import latest_checkpoint
    from acot.train.resume import clear_stale_run

    run = tmp_path / "run"
    shutil.copytree(trained.run_dir, run)
    (run / "mlflow_run.json").write_text("{}")
    same = dataclasses.replace(trained, run_dir=run)
    assert not clear_stale_run(same)  # on_mismatch=refuse: never touches the directory
    restart = dataclasses.replace(same.train.checkpoint, on_mismatch="restart")
    same = dataclasses.replace(same, train=dataclasses.replace(same.train, checkpoint=restart))
    longer = dataclasses.replace(same, train=dataclasses.replace(same.train, steps=same.train.steps + 3))
    assert not clear_stale_run(longer) and latest_checkpoint(run / "checkpoints") is not None  # to resume
    changed = dataclasses.replace(same, train=dataclasses.replace(same.train, seed=5))
    assert clear_stale_run(changed)
    assert latest_checkpoint(run / "checkpoints") is None
    assert not (run / "mlflow_run.json").exists() and not (run / "history.jsonl").exists()
    state, counters = build_state(changed, Dist())  # now a fresh run of the new config
    assert state.step == 0 and counters["resumes"] == 0
    finished = tmp_path / "finished"
    shutil.copytree(trained.run_dir, finished)
    assert clear_stale_run(dataclasses.replace(same, run_dir=finished))  # same config, trained to the end
    assert latest_checkpoint(finished / "checkpoints") is None

"""Ray Train V2 on CPU (gloo): 2 workers, restart-and-resume after an injected fault, global-batch invariance
(against one rank in process).

One local Ray instance serves the module; each `fit` still starts its own worker group (~10-30 s here).
"""

from __future__ import annotations

import importlib.util
import logging

import pytest

from acot.train.checkpoint import checkpoint_dirs
from acot.train.config import RayConfig
from acot.train.loop import Dist, train
from acot.train.ray_trainer import _NOISY_LOGGERS, run_ray_training, runtime_env
from acot.train.tracking import read_history


@pytest.fixture(scope="module")
def ray_local(tmp_path_factory):
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, runtime_env=runtime_env(local=True))
    yield
    ray.shutdown()


def test_quieted_loggers_name_real_ray_modules():
    """The setup hook silences loggers by module name: a Ray upgrade that moves the module must fail here."""
    from acot.train.ray_trainer import quiet_ray_internals

    for name in _NOISY_LOGGERS:
        assert importlib.util.find_spec(name) is not None, name
    quiet_ray_internals()
    assert all(logging.getLogger(name).getEffectiveLevel() == logging.ERROR for name in _NOISY_LOGGERS)


def test_a_private_ray_turns_the_preemption_watcher_off_and_a_cluster_keeps_it():
    """By the name Ray Train reads: an upgrade that renames the switch must fail here, not slow every run."""
    from ray.train.v2._internal.constants import ENABLE_PREEMPTION_WATCHER_ENV_VAR

    assert runtime_env(local=True)["env_vars"][ENABLE_PREEMPTION_WATCHER_ENV_VAR] == "0"
    assert ENABLE_PREEMPTION_WATCHER_ENV_VAR not in runtime_env()["env_vars"]


@pytest.fixture(scope="module")
def two_worker_run(ray_local, make_job, tmp_path_factory):
    job = make_job(tmp_path_factory.mktemp("ray_ref"))
    return job, run_ray_training(job, RayConfig(num_workers=2, max_failures=0))


def test_two_workers_train_and_checkpoint(two_worker_run):
    job, result = two_worker_run
    assert result["step"] == 6 and result["resumes"] == 0 and result["samples"] == 6 * 4
    assert [p.name for p in checkpoint_dirs(job.run_dir / "checkpoints")] == ["step_000003", "step_000006"]
    assert {f.name for f in checkpoint_dirs(job.run_dir / "checkpoints")[-1].glob("rng_rank*")} == {
        "rng_rank0.safetensors",
        "rng_rank1.safetensors",
    }
    history = read_history(job.run_dir)
    assert [s for s, _ in history["loss"]] == [1, 2, 3, 4, 5, 6]
    assert [s for s, _ in history["val/action_mse"]] == [3, 6]


def test_injected_fault_restarts_the_group_and_resumes(two_worker_run, make_job, tmp_path):
    _, reference = two_worker_run
    job = make_job(tmp_path, fail_at_step=5)
    result = run_ray_training(job, RayConfig(num_workers=2, max_failures=1))
    assert (tmp_path / "fault_injected_at_5").exists()
    assert result["resumes"] == 1 and result["steps_this_attempt"] == 3  # restarted from step 3
    assert result["step"] == reference["step"]
    assert result["loss"] == pytest.approx(reference["loss"], abs=1e-4)


def test_global_batch_is_invariant_to_the_number_of_workers(two_worker_run, make_job, tmp_path):
    """2 Ray ranks x 1 micro-batch == 1 rank x 2 accumulation steps. The one-rank side runs the same loop in
    this process (what a 1-worker Ray run calls, at the same thread count) rather than a third worker group."""
    job2, _ = two_worker_run
    job1 = make_job(tmp_path, steps=1, eval_every=1)
    train(job1, Dist())
    first = {name: dict(read_history(j.run_dir)["loss"])[1] for name, j in (("one", job1), ("two", job2))}
    assert first["one"] == pytest.approx(first["two"], rel=1e-5)


@pytest.mark.slow
def test_fsdp2_with_a_fault_matches_ddp(two_worker_run, make_job, tmp_path):
    _, reference = two_worker_run
    job = make_job(tmp_path, fail_at_step=5)
    job = type(job)(**{**job.__dict__, "parallel": "fsdp2"})
    result = run_ray_training(job, RayConfig(num_workers=2, parallel="fsdp2", max_failures=1))
    assert result["resumes"] == 1 and result["step"] == reference["step"]
    assert result["loss"] == pytest.approx(reference["loss"], abs=1e-4)

"""Rollouts on the fake reach suite: Ray == sequential, actor death, resume, fingerprints, batching."""

from __future__ import annotations

import dataclasses
import json

import pytest
import ray

from acot.eval.metrics import EpisodeResult
from acot.eval.results import ResultLog
from acot.eval.rollout import LocalBatchCall, RolloutConfig, run_rollouts
from acot.serve.server import PolicyServer, ServerConfig
from tests.eval.fakes import SPACE, NoisyPController, ReachSuite, make_policy

FINGERPRINT = {"suite": "reach", "policy": "p-controller"}


def outcome(results: list[EpisodeResult]) -> list[tuple]:
    """Everything about an episode except timings (which differ run to run)."""
    return [
        (r.task, r.index, r.seed, r.success, r.length, r.chunks, r.clamped_chunks, r.extra) for r in results
    ]


def run(tmp_path, name, suite=None, **cfg):
    cfg = RolloutConfig(**{"episodes": 4, "progress": False, "replan_steps": 3, **cfg})
    log = ResultLog(tmp_path / name / "episodes.jsonl", FINGERPRINT)
    results = run_rollouts(suite or ReachSuite(), cfg, log, space=SPACE, horizon=4, policy=make_policy)
    return results, log


@pytest.fixture(scope="module")
def ray_local():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    results, _ = run(tmp_path_factory.mktemp("seq"), "seq", workers=0, policy_batch=2)
    return outcome(results)


def test_sequential_run_is_deterministic_and_nontrivial(tmp_path, sequential):
    results, log = run(tmp_path, "again", workers=0, policy_batch=2)
    assert outcome(results) == sequential
    assert len(log) == 8 and [r.key for r in results] == [
        f"{t}/{i}" for t in ("near", "far") for i in range(4)
    ]
    successes = sum(r.success for r in results)
    assert 0 < successes < 8  # the seeds matter: some episodes fail within the budget
    assert all(len(r.policy_ms) == r.chunks and r.length <= 25 for r in results)


def test_ray_workers_give_the_sequential_results_despite_a_dead_worker(ray_local, tmp_path, sequential):
    # One Ray run covers both (starting actors is most of the cost): 2 env workers + the batched policy
    # actor, and the worker that starts far/1 dies the first time.
    suite = ReachSuite(crash_key="far/1", marker_dir=tmp_path)
    results, _ = run(tmp_path, "ray", suite=suite, workers=2)
    assert (tmp_path / "crashed").exists()  # the worker really died once
    assert outcome(results) == sequential  # ... and nothing of it shows in the results
    assert all(len(r.infer_ms) == r.chunks for r in results)  # timed by the policy actor
    lines = (tmp_path / "ray" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 8  # header + each episode exactly once


class _ServedPController:
    """The fake policy behind `acot serve`'s server: one request at a time, seeded by the client."""

    metadata = {"benchmark": "reach"}

    def __init__(self):
        self.policy = make_policy()

    def infer(self, obs, seed=None):
        return self.policy.infer_batch([obs], [seed])[0]


@pytest.mark.parametrize("workers", [0, 2])
def test_rollout_through_a_policy_server_gives_the_in_cluster_results(request, tmp_path, sequential, workers):
    if workers:
        request.getfixturevalue("ray_local")
    served = _ServedPController()
    with PolicyServer(served, ServerConfig(port=0)).start() as server:
        url = f"ws://127.0.0.1:{server.port}"
        results, _ = run(tmp_path, "served", workers=workers, method="server", server=url)
    assert outcome(results) == sequential  # the chunk seeds travelled with the requests
    assert len(served.policy.calls) == sum(r.chunks for r in results)  # every chunk came from the server
    assert all(len(r.infer_ms) == r.chunks for r in results)  # the server's model time, per chunk


@pytest.mark.slow
def test_episode_that_keeps_killing_workers_stops_the_evaluation(ray_local, tmp_path):
    class AlwaysCrash(ReachSuite):
        def make_env(self, task):
            env = super().make_env(task)
            env.reset = lambda episode: __import__("os")._exit(1)
            return env

    with pytest.raises(RuntimeError, match="died 2 times; giving up"):
        run(tmp_path, "doomed", suite=AlwaysCrash(), workers=1, max_episode_retries=1, episodes=1)


def test_interrupted_evaluation_resumes_without_redoing_episodes(tmp_path, sequential, monkeypatch):
    calls = {"n": 0}
    original = LocalBatchCall.__call__

    def interrupt_after_three_episodes(self, obs, seed):
        if calls.get("episodes", 0) >= 3:
            raise KeyboardInterrupt
        return original(self, obs, seed)

    from acot.eval import rollout

    real_run = rollout.EnvWorker.run

    def counting_run(self, episode):
        result = real_run(self, episode)
        calls["episodes"] = calls.get("episodes", 0) + 1
        return result

    monkeypatch.setattr(rollout.EnvWorker, "run", counting_run)
    monkeypatch.setattr(LocalBatchCall, "__call__", interrupt_after_three_episodes)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, "resume", workers=0, policy_batch=2)
    log_path = tmp_path / "resume" / "episodes.jsonl"
    assert len(log_path.read_text().splitlines()) == 1 + 3
    with log_path.open("a") as f:
        f.write('{"task": "near", "ind')  # a write cut short by the kill

    monkeypatch.setattr(LocalBatchCall, "__call__", original)
    calls["episodes"] = 0
    results, _ = run(tmp_path, "resume", workers=0, policy_batch=2)
    assert calls["episodes"] == 5  # only the unfinished ones
    assert outcome(results) == sequential
    assert len(log_path.read_text().splitlines()) == 1 + 8


def test_more_episodes_extend_an_existing_log(tmp_path, sequential):
    run(tmp_path, "grow", workers=0, policy_batch=2, episodes=2)
    results, _ = run(tmp_path, "grow", workers=0, policy_batch=2, episodes=4)
    assert outcome(results) == sequential


def test_a_different_evaluation_cannot_resume_the_log(tmp_path):
    run(tmp_path, "fp", workers=0, episodes=1)
    with pytest.raises(ValueError, match=r"differs in \['policy'\]"):
        ResultLog(tmp_path / "fp" / "episodes.jsonl", {**FINGERPRINT, "policy": "another"})


def test_policy_batch_shape_is_fixed(tmp_path):
    policy = NoisyPController()
    cfg = RolloutConfig(episodes=1, workers=0, policy_batch=3, progress=False)
    log = ResultLog(tmp_path / "b.jsonl", FINGERPRINT)
    run_rollouts(ReachSuite(), cfg, log, space=SPACE, horizon=4, policy=lambda: policy)
    assert policy.calls and all(call == (1, 3) for call in policy.calls)


def test_reference_rows_need_no_policy(tmp_path):
    cfg = RolloutConfig(episodes=2, workers=0, method="random", progress=False)
    results = run_rollouts(ReachSuite(), cfg, ResultLog(tmp_path / "r.jsonl", {}), space=SPACE, horizon=4)
    assert len(results) == 4 and all(r.chunks >= 1 for r in results)
    cfg = dataclasses.replace(cfg, method="expert")
    with pytest.raises(ValueError, match="needs the sim suite"):
        run_rollouts(ReachSuite(), cfg, ResultLog(tmp_path / "e.jsonl", {}), space=SPACE, horizon=4)


def test_policy_method_without_policy_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="needs a policy"):
        run_rollouts(
            ReachSuite(),
            RolloutConfig(workers=0),
            ResultLog(tmp_path / "x.jsonl", {}),
            space=SPACE,
            horizon=4,
        )


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"method": "human"}, "not one of"),
        ({"episodes": 0}, "episodes must be >= 1"),
        ({"workers": -1}, ">= 0"),
        ({"method": "server"}, "rollout.method=server and rollout.server=ws://<host>:<port> go together"),
        ({"server": "ws://127.0.0.1:8000"}, "go together"),
    ],
)
def test_config_errors(kwargs, problem):
    with pytest.raises(ValueError, match=problem):
        RolloutConfig(**kwargs)


def test_log_records_are_json(tmp_path):
    _, log = run(tmp_path, "json", workers=0, episodes=1)
    header, *records = [json.loads(line) for line in log.path.read_text().splitlines()]
    assert header == {"header": FINGERPRINT} and records[0]["extra"]["final_distance"] >= 0

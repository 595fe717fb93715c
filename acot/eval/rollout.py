"""Closed-loop evaluation: Ray env actors stepping simulators, one batched policy actor, resumable results.

    log = ResultLog(run_dir / "episodes.jsonl", fingerprint)
    results = run_rollouts(suite, RolloutConfig(episodes=30, workers=2), log, policy=make_runner, space=..., horizon=10)
    metrics = summarize(results)

Layout (workers=K):

    driver: episode queue, ray.wait over in-flight episodes, ResultLog, progress bar
      |-- EnvWorker x K   (Ray actor, 1 CPU): envs of the suite, run_episode(), MP4s of the first episodes
      |        \\__ policy.infer.remote(obs, seed)      one call per action chunk
      '-- PolicyActor     (Ray async actor, 0 CPU / a GPU): gathers concurrent requests into one batch

`rollout.method=server` replaces the policy actor by a running `acot serve` (the route of env workers whose
simulator lives in another Python environment, and a closed-loop test of the deployed server): each
EnvWorker holds its own acot.serve.client.ServerPolicy connection and sends the chunk seed along, so results
equal an in-cluster run with `policy_batch=1` (the server infers one request at a time).

Determinism: an episode's scene comes from its seed, each chunk's flow noise from (episode seed, chunk
index), and the policy actor always runs the same batch shape (`batch_rows`, padded; see
PolicyRunner.infer_batch), so a chunk does not depend on which requests shared its batch. Evaluations with
any number of workers, and the in-process run (`workers=0`), give identical per-episode results for the same
`batch_rows`.

Fault tolerance: an env actor that dies (segfault in MuJoCo, OOM kill) is replaced and its episode re-run
from its seed, up to `max_episode_retries` times; the policy actor is restarted by Ray itself. Every finished
episode is appended to the log at once, so a killed evaluation resumes without redoing finished episodes.
An exception raised by env or policy code is a bug, not a fault: it stops the evaluation with its traceback.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from acot.data.spec import ActionSpace
from acot.eval.controllers import METHODS, Controller, PolicyCall, make_controller
from acot.eval.envs.base import EpisodeSpec, EvalEnv, Suite, seeded_episodes
from acot.eval.metrics import EpisodeResult
from acot.eval.results import ResultLog
from acot.eval.video import write_mp4
from acot.serve.client import ServerPolicy

logger = logging.getLogger(__name__)


class BatchPolicy(Protocol):
    """What the policy actor serves (PolicyRunner, or a fake in tests)."""

    def infer_batch(
        self, observations: Sequence[dict[str, Any]], seeds: Sequence[int], pad_to: int | None = None
    ) -> list[dict[str, Any]]: ...


@dataclass(frozen=True)
class RolloutConfig:
    episodes: int = 30  # trials per task
    workers: int = 2  # env actors, 1 CPU each; 0: everything in this process, no Ray
    replan_steps: int = 5  # receding horizon: actions executed from each chunk before asking again
    seed: int = 1_000_000  # seed of trial 0 (trial i: seed + i); far from any collection seed
    method: str = "policy"  # policy | server (the policy behind `acot serve`) | expert | random
    server: str | None = None  # method=server: ws://<host>:<port> of a running `acot serve`
    policy_batch: int | None = None  # the policy actor's fixed batch shape; None: one row per worker
    batch_wait_ms: float = 5.0  # how long the policy actor waits for a batch to fill
    videos_per_task: int = 2  # MP4s of the first n trials of each task
    video_fps: int = 20
    max_episode_retries: int = 2  # re-runs of an episode whose env worker died
    env_cache: int = 2  # envs an env worker keeps alive (creating one takes seconds)
    policy_threads: int = 1  # torch threads of the policy actor
    policy_gpus: float | None = None  # None: one GPU when the Ray cluster has one, else CPU
    progress: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"rollout.method={self.method!r} is not one of {METHODS}")
        for name in ("episodes", "replan_steps", "video_fps", "env_cache", "policy_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"rollout.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("workers", "videos_per_task", "max_episode_retries"):
            if getattr(self, name) < 0:
                raise ValueError(f"rollout.{name} must be >= 0, got {getattr(self, name)}")
        if self.policy_batch is not None and self.policy_batch < 1:
            raise ValueError(f"rollout.policy_batch must be >= 1 (or null), got {self.policy_batch}")
        if self.batch_wait_ms < 0:
            raise ValueError("rollout.batch_wait_ms must be >= 0")
        if (self.method == "server") != (self.server is not None):
            raise ValueError(
                "rollout.method=server and rollout.server=ws://<host>:<port> go together "
                f"(got method={self.method!r}, server={self.server!r})"
            )

    @property
    def batch_rows(self) -> int:
        return self.policy_batch or max(1, self.workers)


def chunk_seed(episode_seed: int, chunk: int) -> int:
    """Independent, reproducible noise seed of one policy call."""
    return int(np.random.SeedSequence([episode_seed, chunk]).generate_state(1, np.uint64)[0] >> 1)


# ---------------------------------------------------------------------------------------------------------
# One episode
# ---------------------------------------------------------------------------------------------------------


def run_episode(
    env: EvalEnv,
    controller: Controller,
    episode: EpisodeSpec,
    replan_steps: int,
    video_key: str | None = None,
) -> tuple[EpisodeResult, list[np.ndarray]]:
    """Reset from the episode's seed, then chunk after chunk until success or the step budget.
    -> the result and, with `video_key`, that camera's frames."""
    obs = env.reset(episode)
    controller.begin(env, episode)
    frames = [obs[video_key]] if video_key else []
    steps = chunks = clamped = 0
    policy_ms: list[float] = []
    infer_ms: list[float] = []
    done = False
    while not done:
        start = time.perf_counter()
        out = controller.act(obs, env.instruction, chunk_seed(episode.seed, chunks))
        policy_ms.append((time.perf_counter() - start) * 1e3)
        if "infer_ms" in out:
            infer_ms.append(float(out["infer_ms"]))
        clamped += bool(out.get("safety", {}).get("fired", False))
        chunks += 1
        actions = np.asarray(out["actions"])  # [n, a]
        assert actions.ndim == 2 and len(actions) > 0, actions.shape
        for action in actions[:replan_steps]:
            obs, _, done, _ = env.step(action)
            steps += 1
            if video_key:
                frames.append(obs[video_key])
            if done:
                break
    scores = env.scores() if hasattr(env, "scores") else {}
    result = EpisodeResult(
        task=episode.task,
        index=episode.index,
        seed=episode.seed,
        success=bool(env.is_success()),
        length=steps,
        max_steps=env.max_steps,
        chunks=chunks,
        policy_ms=tuple(policy_ms),
        infer_ms=tuple(infer_ms),
        clamped_chunks=clamped,
        extra=dict(scores),
    )
    return result, frames


# ---------------------------------------------------------------------------------------------------------
# Workers (plain classes; Ray actors when wrapped with ray.remote)
# ---------------------------------------------------------------------------------------------------------


class EnvWorker:
    """Runs episodes of a suite with one controller; keeps the last `env_cache` envs alive."""

    def __init__(
        self,
        suite: Suite,
        cfg: RolloutConfig,
        space: ActionSpace,
        horizon: int,
        policy: PolicyCall | Any | None,  # a PolicyCall, or a Ray handle of a PolicyActor
        video_dir: str | Path | None = None,
        video_key: str | None = None,
    ):
        if policy is not None and not callable(policy):
            import ray

            handle = policy
            policy = lambda obs, seed: ray.get(handle.infer.remote(obs, seed))  # noqa: E731
        self.controller = make_controller(cfg.method, space, horizon, policy)
        self._closable = policy if hasattr(policy, "close") else None  # a ServerPolicy's connection
        self.suite, self.cfg = suite, cfg
        self.video_dir = None if video_dir is None else Path(video_dir)
        self.video_key = video_key
        self._envs: OrderedDict[str, EvalEnv] = OrderedDict()

    def run(self, episode: EpisodeSpec) -> EpisodeResult:
        env = self._env(episode.task)
        record = self.video_dir is not None and self.video_key is not None
        record = record and episode.index < self.cfg.videos_per_task
        result, frames = run_episode(
            env, self.controller, episode, self.cfg.replan_steps, self.video_key if record else None
        )
        if record:
            write_mp4(self.video_dir / episode.task / f"{episode.index:04d}.mp4", frames, self.cfg.video_fps)
        return result

    def _env(self, task: str) -> EvalEnv:
        if task in self._envs:
            self._envs.move_to_end(task)
            return self._envs[task]
        while len(self._envs) >= self.cfg.env_cache:
            _, old = self._envs.popitem(last=False)
            old.close()
        self._envs[task] = env = self.suite.make_env(task)
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        if self._closable is not None:
            self._closable.close()


class PolicyActor:
    """Serves concurrent `infer` calls from all env workers, batched (run as a Ray async actor)."""

    def __init__(self, make_policy: Callable[[], BatchPolicy], batch_rows: int, wait_ms: float, threads: int):
        import torch

        torch.set_num_threads(threads)
        self.policy = make_policy()
        self.batch_rows, self.wait_s = batch_rows, wait_ms / 1e3
        self._queue: list[tuple[dict[str, Any], int, asyncio.Future]] = []
        self._wake: asyncio.Event | None = None
        self._loop_task: asyncio.Task | None = None

    async def infer(self, obs: dict[str, Any], seed: int) -> dict[str, Any]:
        if self._wake is None:  # created here: it must belong to the actor's event loop
            self._wake = asyncio.Event()
            self._loop_task = asyncio.create_task(self._serve())
        future = asyncio.get_running_loop().create_future()
        self._queue.append((obs, seed, future))
        self._wake.set()
        return await future

    async def _serve(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self._queue:
                self._wake.clear()
                await self._wake.wait()
            deadline = loop.time() + self.wait_s
            while len(self._queue) < self.batch_rows and loop.time() < deadline:
                await asyncio.sleep(0.0005)
            batch, self._queue = self._queue[: self.batch_rows], self._queue[self.batch_rows :]
            start = time.perf_counter()
            try:
                # In a thread, so requests keep arriving (and queueing) while the model runs.
                outs = await asyncio.to_thread(
                    self.policy.infer_batch, [b[0] for b in batch], [b[1] for b in batch], self.batch_rows
                )
            except Exception as e:  # every waiting caller gets the error; the actor keeps serving
                for *_, future in batch:
                    future.set_exception(e)
                continue
            ms = (time.perf_counter() - start) * 1e3
            for (*_, future), out in zip(batch, outs):
                future.set_result({**out, "infer_ms": ms})


class LocalBatchCall:
    """The in-process stand-in for the policy actor: the same fixed batch shape, one request at a time."""

    def __init__(self, policy: BatchPolicy, batch_rows: int):
        self.policy, self.batch_rows = policy, batch_rows

    def __call__(self, obs: dict[str, Any], seed: int) -> dict[str, Any]:
        start = time.perf_counter()
        out = self.policy.infer_batch([obs], [seed], self.batch_rows)[0]
        return {**out, "infer_ms": (time.perf_counter() - start) * 1e3}


# ---------------------------------------------------------------------------------------------------------
# The evaluation
# ---------------------------------------------------------------------------------------------------------


def run_rollouts(
    suite: Suite,
    cfg: RolloutConfig,
    log: ResultLog,
    *,
    space: ActionSpace,
    horizon: int,
    policy: Callable[[], BatchPolicy] | None = None,
    video_dir: str | Path | None = None,
    video_key: str | None = None,
) -> list[EpisodeResult]:
    """Runs every episode of the suite not yet in `log`; returns all results in episode order.

    `policy` builds the policy where it runs (inside the policy actor), so weights never travel through
    the object store; `horizon` is the chunk length of the random controller.
    """
    episodes = seeded_episodes(suite.tasks(), cfg.episodes, cfg.seed)
    todo = deque(e for e in episodes if e.key not in log)
    if cfg.method == "policy" and policy is None:
        raise ValueError("rollout.method=policy needs a policy (pass policy=<dir>)")
    # method=server: every env worker holds its own connection to the server (which batches nothing: one
    # model behind a lock), instead of sharing the in-cluster policy actor.
    remote = ServerPolicy(cfg.server) if cfg.method == "server" else None
    bar = tqdm(
        total=len(episodes), initial=len(episodes) - len(todo), desc=suite.name, disable=not cfg.progress
    )
    worker_args = (suite, cfg, space, horizon)
    try:
        if not todo:
            pass
        elif cfg.workers == 0:
            call = LocalBatchCall(policy(), cfg.batch_rows) if cfg.method == "policy" else remote
            worker = EnvWorker(*worker_args, call, video_dir, video_key)
            try:
                for episode in todo:
                    log.append(worker.run(episode))
                    bar.update()
            finally:
                worker.close()
        else:
            _rollouts_on_ray(todo, cfg, log, worker_args, policy, remote, video_dir, video_key, bar)
    finally:
        bar.close()
    missing = [e.key for e in episodes if e.key not in log]
    assert not missing, f"episodes without results: {missing[:5]}"
    return [log.results[e.key] for e in episodes]


def _rollouts_on_ray(
    todo: deque[EpisodeSpec],
    cfg: RolloutConfig,
    log: ResultLog,
    worker_args: tuple,
    policy: Callable[[], BatchPolicy] | None,
    remote: ServerPolicy | None,
    video_dir: str | Path | None,
    video_key: str | None,
    bar: tqdm,
) -> None:
    import ray
    from ray.exceptions import RayActorError

    if not ray.is_initialized():
        raise RuntimeError("run_rollouts(workers > 0) runs on Ray: call ray.init() first (or use workers=0)")
    policy_actor = None
    if cfg.method == "policy":
        gpus = cfg.policy_gpus
        if gpus is None:
            gpus = 1.0 if ray.cluster_resources().get("GPU", 0) >= 1 else 0.0
        policy_actor = (
            ray.remote(PolicyActor)
            .options(num_cpus=0, num_gpus=gpus, max_restarts=2, max_task_retries=2, max_concurrency=1000)
            .remote(policy, cfg.batch_rows, cfg.batch_wait_ms, cfg.policy_threads)
        )
    env_actor = ray.remote(EnvWorker).options(num_cpus=1, max_restarts=0)

    def new_worker():
        return env_actor.remote(*worker_args, policy_actor or remote, video_dir, video_key)

    workers = [new_worker() for _ in range(min(cfg.workers, len(todo)))]
    last_task: list[str | None] = [None] * len(workers)
    inflight: dict[Any, tuple[int, EpisodeSpec]] = {}
    failures: Counter[str] = Counter()

    def submit(slot: int) -> None:
        # Prefer an episode of the task this worker already has an env for: env creation takes seconds.
        episode = next((e for e in todo if e.task == last_task[slot]), None) or todo[0]
        todo.remove(episode)
        inflight[workers[slot].run.remote(episode)] = (slot, episode)
        last_task[slot] = episode.task

    try:
        while todo or inflight:
            busy = {slot for slot, _ in inflight.values()}
            for slot in range(len(workers)):
                if slot not in busy and todo:
                    submit(slot)
            [ref], _ = ray.wait(list(inflight), num_returns=1)
            slot, episode = inflight.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as e:
                failures[episode.key] += 1
                if failures[episode.key] > cfg.max_episode_retries:
                    raise RuntimeError(
                        f"episode {episode.key}: its env worker died {failures[episode.key]} times; giving up "
                        f"(finished episodes are kept in {log.path}). Last error: {e}"
                    ) from e
                logger.warning(
                    "env worker died during %s; replacing it and re-running the episode", episode.key
                )
                workers[slot], last_task[slot] = new_worker(), None
                todo.appendleft(episode)
                continue
            log.append(result)
            bar.update()
    finally:
        for actor in [*workers, *([policy_actor] if policy_actor is not None else [])]:
            ray.kill(actor)

"""Demo collection: scripted experts on Ray actors -> one raw robomimic/LIBERO HDF5 file per task.

    report = collect(CollectConfig(tasks=("lift",), episodes_per_task=20), Path("data/raw"))
    # -> data/raw/lift.hdf5, report["tasks"]["lift"]["success_rate"], ...

Each worker is a Ray actor that owns one SimEnv (rebuilt only when the task changes; jobs
are ordered task by task). Only successful episodes are written; failures are counted
and reported per task.

Determinism: an episode is a pure function of (seed, task, episode index) -- its reset
seed and its noise stream are drawn from a SeedSequence of the three -- and demos are
written in episode order whatever order the workers finish in, so the same config gives
byte-identical files, with any number of workers. Each demo stores its reset `seed` (SimEnv.reset(seed) rebuilds its
initial scene) and `noise_seed`.

DART: the executed action is the expert's plus Gaussian noise on the six arm dimensions
(the gripper command is left clean: a flipped gripper drops the object rather than
teaching a recovery); the recorded action is the clean one.

Missed grasps (`miss_fraction`): in that fraction of the episodes, chosen by seed, a decoy makes the
first grasp `miss_distance` metres off the object in a random lateral direction and the expert takes
over after it closed on nothing (acot.sim.experts.MissedGrasp); the expert's actions are recorded
throughout, so those demos show a policy what to do after a miss. Each such demo stores its
`miss_offset`.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from acot.data.raw_hdf5 import DemoWriter
from acot.sim.env import SimEnv, env_args
from acot.sim.experts import MissedGrasp, grasp_yaw_strategy, make_expert
from acot.sim.render import RenderProfile
from acot.sim.tasks import get_task

DEFAULT_TASKS = ("lift", "stack", "pick_place_can")


@dataclass(frozen=True)
class CollectConfig:
    """What to collect.

    Attributes:
        tasks: sim task names (see acot.sim.tasks.TASKS); ("lift",) is the quick `sim_lift` variant.
        episodes_per_task: episodes attempted per task (failed ones are dropped, not retried).
        seed: base seed; every episode's seeds derive from it.
        noise_scale: std of the DART noise on the executed arm action, in action units.
        grasp_yaw: how the experts turn the gripper before a grasp (acot.sim.experts.GRASP_YAWS): `keep`
            its yaw, or `align` the fingers with a cube's faces.
        miss_fraction: fraction of the episodes whose first grasp is made off the object on purpose, so
            the demo shows the recovery (0: none).
        miss_distance: (min, max) lateral distance in metres of those missed grasps from the object.
        workers: Ray actors (one env and one CPU each).
        render: camera size and renderer settings, as evaluation will use them.
    """

    tasks: tuple[str, ...] = DEFAULT_TASKS
    episodes_per_task: int = 50
    seed: int = 0
    noise_scale: float = 0.1
    grasp_yaw: str = "keep"
    miss_fraction: float = 0.0
    miss_distance: tuple[float, float] = (0.025, 0.045)
    workers: int = 2
    render: RenderProfile = field(default_factory=RenderProfile)

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            raise ValueError(f"CollectConfig.tasks must be a list of task names, e.g. [{self.tasks!r}]")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        if not self.tasks:
            raise ValueError(f"CollectConfig.tasks is empty; choose from {DEFAULT_TASKS}")
        for name in self.tasks:
            get_task(name)  # raises with a did-you-mean hint
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"CollectConfig.tasks lists a task twice: {self.tasks}")
        if self.episodes_per_task < 1:
            raise ValueError(f"CollectConfig.episodes_per_task={self.episodes_per_task}: must be >= 1")
        if self.workers < 1:
            raise ValueError(f"CollectConfig.workers={self.workers}: must be >= 1")
        if not 0.0 <= self.noise_scale <= 1.0:
            raise ValueError(
                f"CollectConfig.noise_scale={self.noise_scale}: use a std in [0, 1] action units"
            )
        if self.seed < 0:
            raise ValueError(f"CollectConfig.seed={self.seed}: must be >= 0")
        grasp_yaw_strategy(self.grasp_yaw)  # raises on an unknown name, listing the known ones
        if not 0.0 <= self.miss_fraction <= 1.0:
            raise ValueError(f"CollectConfig.miss_fraction={self.miss_fraction}: use a fraction in [0, 1]")
        object.__setattr__(self, "miss_distance", tuple(float(d) for d in self.miss_distance))
        distance = self.miss_distance
        if len(distance) != 2 or not 0.0 < distance[0] <= distance[1] <= 0.2:
            raise ValueError(
                f"CollectConfig.miss_distance={list(self.miss_distance)}: give [min, max] metres with "
                "0 < min <= max <= 0.2, e.g. [0.025, 0.045] (a 4 cm cube is missed from ~2.5 cm)"
            )
        if isinstance(self.render, Mapping):
            object.__setattr__(self, "render", RenderProfile(**self.render))


# -----------------------------------------------------------------------------
# One episode


@dataclass(frozen=True)
class EpisodeJob:
    task: str
    episode: int  # index among the task's attempts
    seed: int  # SimEnv.reset seed
    noise_seed: int
    noise_scale: float
    grasp_yaw: str = "keep"
    miss_offset: tuple[float, float, float] | None = None  # [3] metres: the decoy's error (MissedGrasp)


@dataclass
class EpisodeResult:
    job: EpisodeJob
    success: bool
    steps: int
    obs: dict[str, np.ndarray]  # each [T, ...]
    actions: np.ndarray  # [T, 7] clean expert actions
    rewards: np.ndarray  # [T]
    dones: np.ndarray  # [T]


def episode_jobs(cfg: CollectConfig) -> list[EpisodeJob]:
    """All episodes of a run, task by task."""
    jobs = []
    for task in cfg.tasks:
        for episode in range(cfg.episodes_per_task):
            # crc32: a stable task id (Python's hash() is salted per process).
            episode_key = [cfg.seed, zlib.crc32(task.encode()), episode]
            seed, noise_seed = np.random.SeedSequence(episode_key).generate_state(2)
            miss = _miss_offset(cfg, episode_key)
            jobs.append(
                EpisodeJob(task, episode, int(seed), int(noise_seed), cfg.noise_scale, cfg.grasp_yaw, miss)
            )
    return jobs


def _miss_offset(cfg: CollectConfig, episode_key: list[int]) -> tuple[float, float, float] | None:
    # Its own stream (the trailing 1), so the reset and noise seeds stay what they were without misses.
    rng = np.random.default_rng([*episode_key, 1])
    if rng.random() >= cfg.miss_fraction:
        return None
    angle, distance = rng.uniform(0.0, 2 * np.pi), rng.uniform(*cfg.miss_distance)
    return (float(distance * np.cos(angle)), float(distance * np.sin(angle)), 0.0)


def run_episode(env: SimEnv, job: EpisodeJob) -> EpisodeResult:
    """Runs the task's expert for one episode; records the clean actions, executes noisy ones."""
    expert = make_expert(job.task, job.grasp_yaw)
    miss = None
    if job.miss_offset is not None:
        miss = MissedGrasp(expert, make_expert(job.task, job.grasp_yaw), job.miss_offset)
    rng = np.random.default_rng(job.noise_seed)
    obs = env.reset(job.seed)
    (miss or expert).reset(env)
    frames: dict[str, list[np.ndarray]] = collections.defaultdict(list)
    actions, rewards, dones = [], [], []
    done, info = False, {"success": False, "step": 0}
    while not done:
        if miss is None:
            action = executed = expert.act(env)
        else:
            action, executed = miss.act(env)
        noise = np.zeros_like(action)
        noise[:6] = job.noise_scale * rng.standard_normal(6)
        for key, value in obs.items():
            frames[key].append(value)
        obs, reward, done, info = env.step(np.clip(executed + noise, -1.0, 1.0))
        actions.append(action)
        rewards.append(reward)
        dones.append(info["success"])
    return EpisodeResult(
        job=job,
        success=info["success"],
        steps=info["step"],
        obs={k: np.stack(v) for k, v in frames.items()},
        actions=np.asarray(actions, dtype=np.float64),
        rewards=np.asarray(rewards, dtype=np.float64),
        dones=np.asarray(dones, dtype=np.uint8),
    )


class EpisodeWorker:
    """Ray actor body: one env, rebuilt when a job for another task arrives."""

    def __init__(self, render: RenderProfile) -> None:
        self._render = render
        self._env: SimEnv | None = None

    def run(self, job: EpisodeJob) -> EpisodeResult:
        if self._env is None or self._env.task.name != job.task:
            if self._env is not None:
                self._env.close()
            self._env = SimEnv(job.task, self._render)
        return run_episode(self._env, job)


# -----------------------------------------------------------------------------
# The run


def collect(cfg: CollectConfig, output_dir: Path) -> dict[str, Any]:
    """Collects demos into `<output_dir>/<task>.hdf5` and returns a JSON-ready report."""
    import ray

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    started_ray = not ray.is_initialized()
    if started_ray:
        # "local": never attach to a cluster named by RAY_ADDRESS by accident.
        ray.init(address="local", num_cpus=cfg.workers, include_dashboard=False, log_to_driver=False)
    elif (cpus := ray.cluster_resources().get("CPU", 0)) < cfg.workers:
        # Actors that cannot be placed would wait forever.
        raise ValueError(
            f"collect.workers={cfg.workers} but the running Ray cluster has {cpus:g} CPUs; lower workers"
        )
    # Without `workers`: parallelism does not change the data, so neither does it change the file.
    recorded = {k: v for k, v in _config_dict(cfg).items() if k != "workers"}
    writers: dict[str, DemoWriter] = {}
    workers = []
    try:
        for task in cfg.tasks:
            spec = get_task(task)
            writers[task] = DemoWriter(
                output_dir / f"{task}.hdf5",
                env_args=env_args(spec, cfg.render),
                language_instruction=spec.instruction,
                problem_name=task,
                attrs={"collect": recorded},
            )
        actor = ray.remote(num_cpus=1)(EpisodeWorker)
        workers = [actor.remote(cfg.render) for _ in range(cfg.workers)]
        start = time.perf_counter()
        stats = _run_jobs(episode_jobs(cfg), workers, writers)
        seconds = time.perf_counter() - start
    except BaseException:
        for writer in writers.values():
            writer.abort()
        raise
    finally:
        for worker in workers:
            ray.kill(worker)
        if started_ray:
            ray.shutdown()
    files = {task: writer.close() for task, writer in writers.items()}
    return _report(cfg, stats, files, seconds)


def _run_jobs(jobs: list[EpisodeJob], workers: list, writers: dict[str, DemoWriter]) -> dict[str, dict]:
    """Keeps every worker busy; writes each task's results in episode order. Returns per-task stats."""
    import ray

    stats = {
        task: {"episodes": 0, "successes": 0, "lengths": [], "missed": 0, "missed_kept": 0}
        for task in writers
    }
    # Results wait here until every earlier episode of their task is in, so demo order is episode order.
    pending: dict[str, dict[int, EpisodeResult]] = {task: {} for task in writers}
    next_episode = dict.fromkeys(writers, 0)
    queue = collections.deque(jobs)
    in_flight, idle = {}, list(workers)
    with tqdm(total=len(queue), desc="collect", unit="ep") as bar:
        while queue or in_flight:
            while queue and idle:
                worker = idle.pop()
                in_flight[worker.run.remote(queue.popleft())] = worker
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            idle.append(in_flight.pop(ref))
            result: EpisodeResult = ray.get(ref)
            task = result.job.task
            pending[task][result.job.episode] = result
            while next_episode[task] in pending[task]:
                _record(pending[task].pop(next_episode[task]), writers[task], stats[task])
                next_episode[task] += 1
            bar.update()
            bar.set_postfix({t: f"{s['successes']}/{s['episodes']}" for t, s in stats.items()})
    return stats


def _record(result: EpisodeResult, writer: DemoWriter, stats: dict[str, Any]) -> None:
    job = result.job
    stats["episodes"] += 1
    stats["lengths"].append(result.steps)
    stats["missed"] += job.miss_offset is not None
    if not result.success:
        return
    stats["successes"] += 1
    attrs = {"seed": job.seed, "noise_seed": job.noise_seed, "episode": job.episode}
    if job.miss_offset is not None:
        stats["missed_kept"] += 1
        attrs["miss_offset"] = np.asarray(job.miss_offset)
    writer.add(result.obs, result.actions, result.rewards, result.dones, attrs=attrs)


def _report(cfg: CollectConfig, stats: dict, files: dict[str, Path], seconds: float) -> dict[str, Any]:
    tasks = {}
    for task, s in stats.items():
        lengths = np.asarray(s["lengths"])
        tasks[task] = {
            "file": files[task].name,
            "episodes": s["episodes"],
            "successes": s["successes"],
            "failures": s["episodes"] - s["successes"],
            "success_rate": s["successes"] / s["episodes"],
            "mean_length": float(lengths.mean()),
            "max_length": int(lengths.max()),
            # episodes whose first grasp was missed on purpose, and those of them kept (they succeeded)
            "missed_grasp_episodes": s["missed"],
            "missed_grasp_demos": s["missed_kept"],
        }
    steps = sum(sum(s["lengths"]) for s in stats.values())
    return {
        "tasks": tasks,
        "episodes": sum(t["episodes"] for t in tasks.values()),
        "successes": sum(t["successes"] for t in tasks.values()),
        "seconds": seconds,
        "env_steps_per_second": steps / seconds,
        "config": _config_dict(cfg),
    }


def _config_dict(cfg: CollectConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["tasks"] = list(cfg.tasks)
    d["render"] = cfg.render.to_dict()
    return json.loads(json.dumps(d))

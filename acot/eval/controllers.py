"""What acts in an evaluation episode: the trained policy, or a reference row (scripted expert, random).

The method half of the task x method split: a controller knows nothing about the benchmark beyond its
action space, and a suite knows nothing about who acts in it.

    controller.begin(env, episode)                 # once per episode
    chunk = controller.act(obs, prompt, seed)      # {"actions": [n, a], optional "infer_ms", "safety"}

The episode loop (rollout.run_episode) executes the first `replan_steps` actions of each chunk (receding
horizon). The expert returns one action per call, i.e. re-plans every step, as it does at collection time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from acot.data.spec import ActionSpace
from acot.eval.envs.base import EpisodeSpec, EvalEnv, Obs

METHODS = ("policy", "server", "expert", "random")  # server: the policy behind `acot serve`

# obs (policy features + "prompt"), seed -> the policy's output for one chunk
PolicyCall = Callable[[dict[str, Any], int], dict[str, Any]]


class Controller(Protocol):
    def begin(self, env: EvalEnv, episode: EpisodeSpec) -> None: ...

    def act(self, obs: Obs, prompt: str, seed: int) -> dict[str, Any]: ...


class PolicyController:
    """The trained policy, behind whatever transport `call` uses (a Ray actor, a local runner, a socket)."""

    def __init__(self, call: PolicyCall):
        self._call = call

    def begin(self, env: EvalEnv, episode: EpisodeSpec) -> None:
        pass  # the policy is stateless between chunks

    def act(self, obs: Obs, prompt: str, seed: int) -> dict[str, Any]:
        return self._call({**obs, "prompt": prompt}, seed)


class ExpertController:
    """acot.sim's scripted expert: privileged simulator state, so only suites backed by a SimEnv."""

    def begin(self, env: EvalEnv, episode: EpisodeSpec) -> None:
        from acot.sim.experts import make_expert

        sim_env = getattr(env, "sim_env", None)
        if sim_env is None:
            raise ValueError(
                f"rollout.method=expert needs the sim suite (scripted experts read simulator state); "
                f"{type(env).__name__} has none"
            )
        self._env = sim_env
        self._expert = make_expert(episode.task)
        self._expert.reset(sim_env)

    def act(self, obs: Obs, prompt: str, seed: int) -> dict[str, Any]:
        return {"actions": np.asarray(self._expert.act(self._env), np.float32)[None]}  # [1, a]


class RandomController:
    """Uniform actions inside the declared bounds: the floor a policy has to beat."""

    def __init__(self, space: ActionSpace, horizon: int):
        self.low, self.high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
        self.horizon = horizon

    def begin(self, env: EvalEnv, episode: EpisodeSpec) -> None:
        pass

    def act(self, obs: Obs, prompt: str, seed: int) -> dict[str, Any]:
        rng = np.random.default_rng(seed)
        return {"actions": rng.uniform(self.low, self.high, (self.horizon, len(self.low))).astype(np.float32)}


def make_controller(method: str, space: ActionSpace, horizon: int, policy: PolicyCall | None) -> Controller:
    if method in ("policy", "server"):
        if policy is None:
            need = "policy=<dir>" if method == "policy" else "rollout.server=ws://<host>:<port>"
            raise ValueError(f"rollout.method={method} needs a policy (pass {need})")
        return PolicyController(policy)
    if method == "expert":
        return ExpertController()
    if method == "random":
        return RandomController(space, horizon)
    raise ValueError(f"rollout.method={method!r} is not one of {METHODS}")

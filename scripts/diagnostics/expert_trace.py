"""Where does a sim policy go wrong? Closed-loop episodes with the scripted expert's answer at every state.

    .venv/bin/python scripts/diagnostics/expert_trace.py --policy runs/sim/policy --task lift --episodes 20

Runs the policy closed loop through `acot rollout`'s own episode loop (`acot.eval.rollout.run_episode`: one
chunk per `--replan` steps, the same per-chunk seeds, preprocessing through PolicyRunner), and at every
visited state also asks the task's scripted expert what it would do (the expert is queried, never executed:
DAgger's labelling without the aggregation). Per episode it reports success, length, the gripper-to-object
offset (cm) when the policy first commands the gripper closed, the per-phase mean |policy - expert| of the
position commands, and over all episodes the correlation of the policy's first yaw command with the
expert's. A policy that estimates the environment state (`model.conditioning.kind=object_state`) also
reports its closed-loop estimate of the object's offset against the simulator's (per chunk, slot 0: the
cube, cubeA or the can): the mean absolute error per axis over all chunks and over the chunks that start
within `NEAR_CM` of the object. With `--output` the summary and the per-step traces are written as JSON.

Readings of this trace are in docs/experiments/sim-log.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from acot.eval.controllers import PolicyController  # noqa: E402
from acot.eval.envs.base import EpisodeSpec  # noqa: E402
from acot.eval.policy_runner import PolicyRunner  # noqa: E402
from acot.eval.rollout import run_episode  # noqa: E402
from acot.eval.suites import build_suite  # noqa: E402
from acot.sim.experts import GRASP_YAWS, ScriptedExpert, make_expert  # noqa: E402
from pipelines.cli import compose  # noqa: E402
from pipelines.common import dataset_spec, plain  # noqa: E402
from pipelines.serve import policy_settings  # noqa: E402

OBJECT_POS = {"lift": "cube_pos", "stack": "cubeA_pos", "pick_place_can": "Can_pos"}
YAW, GRIPPER = 5, 6  # action dims: [dx, dy, dz, droll, dpitch, dyaw, gripper]
NEAR_CM = 5.0  # "near the object": where a misread offset turns into a missed grasp


class LabelledEnv:
    """A sim eval env that, before every step, records the state and what the scripted expert would command
    there; `acot.eval.rollout.run_episode` drives it exactly as it drives the plain env."""

    def __init__(self, env, expert_for: Callable[[], ScriptedExpert]):
        self.env, self.expert_for = env, expert_for
        self.steps: list[dict] = []
        self.sim_env = env.sim_env
        self._object = OBJECT_POS[env.sim_env.task.name]
        # set by the policy call before a chunk's first step: its estimate of observation.environment_state
        self.estimate: np.ndarray | None = None

    instruction = property(lambda self: self.env.instruction)
    max_steps = property(lambda self: self.env.max_steps)

    def reset(self, episode: EpisodeSpec):
        obs = self.env.reset(episode)
        self.expert, self.steps = self.expert_for(), []
        self.expert.reset(self.sim_env)
        return obs

    def step(self, action: np.ndarray):
        state = self.sim_env.privileged_state()
        label = self.expert.act(self.sim_env)  # advances the expert's phase machine on the visited state
        row = {
            "phase": self.expert.phase,
            "eef": state["robot0_eef_pos"].tolist(),
            "object": state[self._object].tolist(),
            "policy": np.asarray(action).tolist(),
            "expert": label.tolist(),
        }
        if self.estimate is not None:  # a chunk's first step: the state the policy saw
            row["estimate"] = np.asarray(self.estimate[:3], float).tolist()  # slot 0, object - gripper (m)
            self.estimate = None
        self.steps.append(row)
        return self.env.step(action)

    def is_success(self) -> bool:
        return self.env.is_success()


def summarize(steps: list[dict], success: bool) -> dict:
    policy = np.array([s["policy"] for s in steps])  # [T, 7]
    expert = np.array([s["expert"] for s in steps])
    offset = np.array([s["eef"] for s in steps]) - np.array([s["object"] for s in steps])  # [T, 3] m
    closes = np.flatnonzero(policy[:, GRIPPER] > 0)
    phases = [s["phase"] for s in steps]
    per_phase = {
        p: round(float(np.abs(policy[m, :3] - expert[m, :3]).mean()), 3)
        for p in dict.fromkeys(phases)
        for m in [np.array([q == p for q in phases])]
    }
    return {
        "success": success,
        "length": len(steps),
        "first_close_step": int(closes[0]) if len(closes) else None,
        "first_close_offset_cm": (offset[closes[0]] * 100).round(2).tolist() if len(closes) else None,
        "position_error_by_phase": per_phase,
        "first_yaw": [float(policy[0, YAW]), float(expert[0, YAW])],
        **estimate_errors(steps),
    }


def estimate_errors(steps: list[dict]) -> dict:
    """Mean |estimate - truth| per axis (cm) over the chunk starts, all and within NEAR_CM of the object."""
    rows = [s for s in steps if "estimate" in s]
    if not rows:
        return {}
    truth = (np.array([s["object"] for s in rows]) - np.array([s["eef"] for s in rows])) * 100  # [c, 3] cm
    error = np.abs(np.array([s["estimate"] for s in rows]) * 100 - truth)
    near = np.linalg.norm(truth, axis=1) < NEAR_CM

    def mean(e: np.ndarray) -> list[float] | None:
        return e.mean(0).round(2).tolist() if len(e) else None

    return {"estimate_error_cm": mean(error), "estimate_error_near_cm": mean(error[near])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, required=True, help="a policy directory (<run>/policy)")
    parser.add_argument("--benchmark", default="sim", help="the benchmark the policy was trained on")
    parser.add_argument("--task", default="lift", choices=sorted(OBJECT_POS))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--replan", type=int, default=5)
    parser.add_argument("--max-steps", type=int, default=None, help="default: the task's budget")
    parser.add_argument("--grasp-yaw", default="keep", choices=sorted(GRASP_YAWS), help="the demos' expert")
    parser.add_argument("--seed", type=int, default=100_000, help="episode i resets with seed + i")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the benchmark, as given to training")
    args = parser.parse_args()
    if not (args.policy / "config.json").is_file():
        raise SystemExit(f"--policy {args.policy}: not a policy directory (no config.json); use <run>/policy")

    overrides = [f"benchmark={args.benchmark}", f"policy={args.policy}", *args.overrides]
    if args.max_steps is not None:
        overrides.append(f"+rollout.env.max_steps.{args.task}={args.max_steps}")
    cfg = compose(overrides)
    spec = dataset_spec(cfg)
    env_cfg = plain(cfg.rollout)["env"]
    if env_cfg.get("kind") != "sim":
        raise SystemExit(f"--benchmark {args.benchmark}: the expert trace needs the sim suite")
    inference, safety = policy_settings(cfg)
    runner = PolicyRunner.from_dir(str(args.policy), spec, inference, safety)
    env = LabelledEnv(
        build_suite(env_cfg, spec).make_env(args.task), lambda: make_expert(args.task, args.grasp_yaw)
    )

    def call(obs: dict, seed: int) -> dict:
        out = runner.infer(obs, seed=seed)
        env.estimate = out.get("env_state")
        return out

    controller = PolicyController(call)
    episodes = []
    for i in range(args.episodes):
        episode = EpisodeSpec(task=args.task, index=i, seed=args.seed + i)
        result, _ = run_episode(env, controller, episode, args.replan)
        row = summarize(env.steps, result.success)
        print(json.dumps({"episode": i, **row}), flush=True)
        episodes.append({**row, "seed": episode.seed, "steps": env.steps})
    env.env.close()
    first = np.array([e["first_yaw"] for e in episodes])
    corr = float(np.corrcoef(first.T)[0, 1]) if len(first) > 2 and first.std(0).min() > 0 else None
    summary = {
        "task": args.task,
        "episodes": len(episodes),
        "successes": sum(e["success"] for e in episodes),
        "first_yaw_correlation": corr,
    }
    for outcome, group in (("successes", True), ("failures", False)):
        near = [
            e["estimate_error_near_cm"]
            for e in episodes
            if e["success"] == group and e.get("estimate_error_near_cm")
        ]
        if near:
            summary[f"estimate_error_near_cm_{outcome}"] = np.mean(near, axis=0).round(2).tolist()
    print(json.dumps(summary))
    if args.output is not None:
        args.output.write_text(json.dumps({**summary, "traces": episodes}))


if __name__ == "__main__":
    main()

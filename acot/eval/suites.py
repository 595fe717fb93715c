"""Benchmark adapters by name: `build_suite({"kind": "libero", ...}, spec)` -> a Suite (see envs/base.py).

Each kind is a (config dataclass, suite class) pair in its own module under envs/; adding a benchmark adds
one module and one line here, and touches neither the rollout loop nor the controllers.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import subprocess
from pathlib import Path
from typing import Any

from acot.configs import from_dict
from acot.data.spec import DatasetSpec
from acot.eval.envs.base import Suite

# kind -> (module, config class, suite class); modules are imported on use, so a missing optional
# simulator (LIBERO, VLABench) only matters to the suite that needs it.
SUITES: dict[str, tuple[str, str, str]] = {
    "sim": ("acot.eval.envs.sim", "SimSuiteConfig", "SimSuite"),
    "libero": ("acot.eval.envs.libero", "LiberoSuiteConfig", "LiberoSuite"),
    "libero_plus": ("acot.eval.envs.libero_plus", "LiberoPlusSuiteConfig", "LiberoPlusSuite"),
    "vlabench": ("acot.eval.envs.vlabench", "VLABenchSuiteConfig", "VLABenchSuite"),
}


# kind -> the simulator package its environments import (None: this environment has it, robosuite / MuJoCo)
SIMULATOR_PACKAGES: dict[str, str | None] = {
    "sim": None,
    "libero": "libero",
    "libero_plus": "libero",
    "vlabench": "VLABench",
}


def simulator_missing(env: dict[str, Any], timeout_s: float = 120.0) -> str | None:
    """Why the suite of ``env`` (a rollout.env section) cannot run on this machine, or None when it can: its
    simulator package imports in ``env.python`` (its own venv) or, without one, in this process."""
    kind = (env or {}).get("kind")
    if kind not in SUITES:
        return f"rollout.env.kind={kind!r} has no simulator here (a real robot is evaluated open loop)"
    package = SIMULATOR_PACKAGES[kind]
    if package is None:
        return None
    python = env.get("python")
    if not python:
        # (in this process the suite imports the package directly, as envs/<kind>.py does without env.python)
        if importlib.util.find_spec(package) is not None:
            return None
        return (
            f"{package} is not importable here and rollout.env.python is not set: install {kind} in its own venv "
            f"(acot/eval/envs/{kind}.py says how) and name its interpreter in rollout.env.python"
        )
    path = Path(str(python)).expanduser()
    if not path.is_file():
        return f"rollout.env.python={path} does not exist: point it at the {kind} venv's interpreter"
    # what the rollout's child process imports, in the environment SubprocessEnv gives it
    from acot.eval.envs.subprocess_env import child_environment

    child = child_environment({"LIBERO_CONFIG_PATH": str(env["config_path"])} if env.get("config_path") else None)
    try:
        done = subprocess.run(
            [str(path), "-c", f"import {package}, acot.eval.envs.subprocess_env"],
            stdin=subprocess.DEVNULL,  # some LIBERO builds ask questions on first import
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env=child,
        )
    except subprocess.TimeoutExpired:
        return f"importing {package} in {path} took over {timeout_s:.0f} s"
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["?"])[-1]
        return f"{path} cannot import {package}: {last}"
    return None


def build_suite(env: dict[str, Any], spec: DatasetSpec) -> Suite:
    env = dict(env or {})
    kind = env.pop("kind", None)
    if kind not in SUITES:
        close = difflib.get_close_matches(str(kind), SUITES, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"rollout.env.kind={kind!r} is not one of {sorted(SUITES)}.{hint}")
    module_name, config_name, suite_name = SUITES[kind]
    module = importlib.import_module(module_name)
    config = from_dict(getattr(module, config_name), env, "rollout.env")
    return getattr(module, suite_name)(config, spec)

"""The env side of subprocess_env runs inside a simulator's own venv (LIBERO's has numpy, msgpack, Pillow and
the simulator, nothing of ours): its imports must not reach h5py, torch, LeRobot, Ray, Hydra or websockets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ABSENT = ("h5py", "torch", "lerobot", "ray", "hydra", "omegaconf", "websockets", "pandas")
CHECK = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {absent!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (absent from a simulator venv)")
sys.meta_path.insert(0, Block())
import acot.eval.envs.subprocess_env, {module}
"""


@pytest.mark.parametrize("module", ["acot.eval.envs.libero", "acot.eval.envs.vlabench"])
def test_env_side_modules_import_in_a_bare_simulator_venv(module):
    code = CHECK.format(absent=set(ABSENT), module=module)
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]

"""Run an env in another Python environment and drive it from this one, over a pipe.

LIBERO's offline package pins robosuite 1.4 and numpy < 2, which cannot live beside lerobot; so its envs run
in their own venv, in a child process, and the Ray env worker here holds a proxy:

    env = SubprocessEnv("/opt/libero-venv/bin/python", "acot.eval.envs.libero:LiberoRawEnv", {"suite": ...})
    raw = env.call("reset", 7, 0)          # any method of the remote object, args/results msgpack-numpy

The child runs `python -m acot.eval.envs.subprocess_env <module:factory> <json kwargs>` with this repository
on PYTHONPATH; it needs only numpy, msgpack and Pillow besides the simulator, since the modules it imports
(this one, acot.serve.protocol, the raw env's module and acot.data.spec / images) import nothing heavier
(tests/eval/test_env_imports.py pins it). Frames are a 4-byte
length + one msgpack value. The child's stdout is moved to stderr and its stdin to /dev/null before the
factory runs, so a simulator that prints or prompts cannot corrupt the protocol. A child that dies takes the proxy with it (`EnvProcessDied`): the
Ray worker holding it then dies too, and rollout.py re-runs the episode on a fresh worker.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any, BinaryIO

from acot.serve.protocol import packb, unpackb

REPO_ROOT = Path(__file__).resolve().parents[3]
_HEADER = struct.Struct("<I")


class EnvProcessDied(RuntimeError):
    pass


def _write(stream: BinaryIO, value: Any) -> None:
    data = packb(value)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read(stream: BinaryIO) -> Any:
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        raise EOFError
    (n,) = _HEADER.unpack(header)
    data = stream.read(n)
    if len(data) < n:
        raise EOFError
    return unpackb(data)


def child_environment(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of an env's child process: this one's plus ``extra``, this repository importable, and
    not this venv (the child is another venv's interpreter)."""
    env = {**os.environ, **(extra or {})}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    env.pop("VIRTUAL_ENV", None)
    return env


class SubprocessEnv:
    """A proxy of `factory(**kwargs)` living in a child process of `python`."""

    def __init__(
        self, python: str | Path, factory: str, kwargs: dict[str, Any], env: dict[str, str] | None = None
    ):
        python = Path(python)
        if not python.exists():
            raise ValueError(
                f"rollout.env.python={python} does not exist; point it at the env's venv interpreter"
            )
        child_env = child_environment(env)
        self._proc = subprocess.Popen(
            [str(python), "-m", "acot.eval.envs.subprocess_env", factory, json.dumps(kwargs)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=child_env,
        )
        self.describe = self.call("__describe__")  # waits until the env is built (or raises)

    def call(self, method: str, *args: Any) -> Any:
        try:
            _write(self._proc.stdin, {"method": method, "args": list(args)})
            reply = _read(self._proc.stdout)
        except (BrokenPipeError, EOFError):
            code = self._proc.wait(timeout=30)
            raise EnvProcessDied(f"env process exited with code {code} during {method}()") from None
        if "error" in reply:
            raise RuntimeError(f"env process: {method}() failed:\n{reply['error']}")
        return reply["result"]

    def close(self) -> None:
        if self._proc.poll() is None:
            with contextlib.suppress(EnvProcessDied, RuntimeError):  # a dead child needs no goodbye
                self.call("__close__")
            self._proc.wait(timeout=30)


def serve(factory: str, kwargs: dict[str, Any]) -> None:
    """The child's loop: build the object, then answer calls until stdin closes or __close__."""
    import traceback

    protocol_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # prints of the simulator go to stderr
    sys.stdout = sys.stderr
    # The protocol moves off fd 0 too: a simulator that asks a question on import (some `libero`
    # distributions do) reads end-of-file and fails with its traceback, instead of eating request bytes.
    protocol_in = os.fdopen(os.dup(0), "rb")
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    sys.stdin = open(os.devnull)  # noqa: SIM115 - lives as long as the process
    module_name, _, attr = factory.partition(":")
    try:
        target = getattr(importlib.import_module(module_name), attr)(**kwargs)
        describe = target.describe() if hasattr(target, "describe") else {}
    except Exception:
        _read(protocol_in)
        _write(protocol_out, {"error": traceback.format_exc()})
        return
    while True:
        try:
            request = _read(protocol_in)
        except EOFError:
            break
        method = request["method"]
        if method == "__describe__":
            _write(protocol_out, {"result": describe})
            continue
        if method == "__close__":
            if hasattr(target, "close"):
                target.close()
            _write(protocol_out, {"result": None})
            break
        try:
            _write(protocol_out, {"result": getattr(target, method)(*request["args"])})
        except Exception:
            _write(protocol_out, {"error": traceback.format_exc()})


if __name__ == "__main__":
    serve(sys.argv[1], json.loads(sys.argv[2]))

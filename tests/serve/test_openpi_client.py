"""openpi-client 0.1.2's WebsocketClientPolicy, unmodified, in its own venv (it pins numpy < 2), against us.

The venv is built once per machine with uv from the registry (~1 s with a warm uv cache) and reused from
the temp dir: that is how a robot or the LIBERO env workers talk to `acot serve` from another environment.
"""

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

OPENPI_CLIENT = "openpi-client==0.1.2"
# 0.1.2 imports typing_extensions without declaring it (its METADATA lists dm-tree, msgpack, numpy, pillow,
# websockets only), so a clean venv needs it named explicitly.
CLIENT_PACKAGES = (OPENPI_CLIENT, "typing-extensions==4.16.0")

# Runs inside the client venv: numpy 1.x, openpi_client, no acot.
CLIENT_SCRIPT = r"""
import json, sys
import numpy as np
from openpi_client import image_tools, websocket_client_policy

client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=int(sys.argv[1]))
rng = np.random.default_rng(0)
out = {"numpy": np.__version__, "metadata": client.get_server_metadata()}
# openpi's LIBERO example: its own keys, images resized with padding on the client, 224 x 224.
obs = {
    "observation/image": image_tools.convert_to_uint8(image_tools.resize_with_pad(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), 224, 224)),
    "observation/wrist_image": rng.integers(0, 256, (100, 80, 3), dtype=np.uint8),
    "observation/state": rng.normal(size=5),
    "prompt": "put the bowl on the plate",
}
reply = client.infer(obs)
out["actions"] = [list(reply["actions"].shape), str(reply["actions"].dtype)]
out["coarse_actions"] = list(reply["coarse_actions"].shape)
out["infer_ms"] = reply["server_timing"]["infer_ms"]
try:
    client.infer({**obs, "observation/state": np.zeros(2)})
except RuntimeError as e:
    out["error"] = str(e)
out["after_error"] = list(client.infer(obs)["actions"].shape)
print(json.dumps(out))
"""


def _python312() -> Path | None:
    root = os.environ.get("PYENV_ROOT") or (
        shutil.which("pyenv")
        and subprocess.run(["pyenv", "root"], capture_output=True, text=True, check=False).stdout.strip()
    )
    candidate = Path(root or Path.home() / ".pyenv") / "versions" / "3.12.1" / "bin" / "python"
    return candidate if candidate.exists() else None


def _uv(python: Path | None) -> list[str] | None:
    """uv on PATH, else the one scripts/env.sh installs into Python 3.12 (`python -m uv`)."""
    if shutil.which("uv"):
        return [shutil.which("uv")]
    if (
        python is not None
        and subprocess.run([str(python), "-m", "uv", "--version"], capture_output=True).returncode == 0
    ):
        return [str(python), "-m", "uv"]
    return None


@pytest.fixture(scope="session")
def client_python() -> Path:
    python = _python312()
    uv = _uv(python)
    if uv is None or python is None:
        pytest.skip("needs uv and pyenv's Python 3.12.1 to build the openpi-client venv")
    venv = Path(tempfile.gettempdir()) / "acot-test-venvs" / OPENPI_CLIENT.replace("==", "-")
    if not (venv / ".complete").exists():
        shutil.rmtree(venv, ignore_errors=True)
        env = {**os.environ, "UV_PYTHON_DOWNLOADS": "never"}
        subprocess.run([*uv, "venv", "-q", "--python", str(python), str(venv)], check=True, env=env)
        subprocess.run(
            [*uv, "pip", "install", "-q", "--python", str(venv / "bin" / "python"), *CLIENT_PACKAGES],
            check=True,
            env=env,
            timeout=300,
        )
        (venv / ".complete").touch()
    return venv / "bin" / "python"


def test_unmodified_openpi_client_round_trip(server, client_python):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    done = subprocess.run(
        [str(client_python), "-c", CLIENT_SCRIPT, str(server.port)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["numpy"].startswith("1.")  # really the separate environment
    assert out["metadata"]["action_dim"] == 4 and out["metadata"]["protocol"] == "openpi-msgpack-numpy"
    assert out["actions"] == [[6, 4], "float32"] and out["coarse_actions"] == [4, 4]
    assert out["infer_ms"] > 0
    assert "Error in inference server" in out["error"] and "must be 5 numbers" in out["error"]
    assert out["after_error"] == [6, 4]

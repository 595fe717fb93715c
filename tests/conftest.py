"""Fixtures shared across test packages: a real `mlflow server` process on loopback."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

# The tiny training dataset of tests/train/conftest.py (4 episodes x 30 frames, 32 px cameras) as plain
# overrides of the `sim` benchmark: what CLI-level tests pass to `acot train` and friends.
TINY_TRAIN = [
    "recipe=sim_plain",
    "model=tiny",
    "model.max_token_len=48",
    "benchmark.spec.chunk.action_horizon=6",
    "benchmark.spec.chunk.ref_horizon=4",
    "train.global_batch_size=2",
    "train.eval_every=2",
    "train.log_every=1",
    "train.data.loader_workers=0",
    "train.data.val_fraction=0.25",
    "train.data.val_samples=2",
    "ray.num_workers=1",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, proc: subprocess.Popen, what: str, timeout_s: float = 90) -> None:
    """Poll ``url`` until it answers; fail the test if ``proc`` exits or the deadline passes."""
    deadline = time.time() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except urllib.error.HTTPError:  # it answers (e.g. 401 without a token): up
            return
        except OSError:
            if time.time() > deadline or proc.poll() is not None:
                proc.kill()
                pytest.fail(f"{what} did not come up at {url}")
            time.sleep(0.5)


def stop_ray_node(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """Stop a `ray start --block` started with start_new_session=True, and everything it started: SIGTERM (it
    stops its processes), then SIGKILL to its process group after ``grace_s``. Never `ray stop`: it stops every
    Ray cluster on the machine."""
    import contextlib
    import os
    import signal

    if proc.poll() is None:
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace_s)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """A tracking server with a sqlite backend and a local artifact store -> its URI."""
    base = tmp_path_factory.mktemp("mlflow")
    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "server",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
        "--backend-store-uri",
        f"sqlite:///{base / 'mlflow.db'}",
        "--artifacts-destination",
        str(base / "art"),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    uri = f"http://127.0.0.1:{port}"
    wait_http(uri + "/health", proc, "mlflow server")
    yield uri
    proc.terminate()
    proc.wait(timeout=30)

"""Fixtures shared across test packages: a real `mlflow server` process on loopback, and a real PostgreSQL
server (initdb into a temporary directory, `postgres` on loopback) for the RDB paths of sweeps and MLflow."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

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


def _postgres_bin(name: str) -> str | None:
    import glob
    import shutil

    found = shutil.which(name)
    if found:
        return found
    versions = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))  # Debian keeps them off PATH
    return versions[-1] if versions else None


@pytest.fixture(scope="session")
def postgres():
    """A PostgreSQL server of its own, reachable only through a Unix socket in a private directory (trust auth
    is safe there), fsync off -> a function that creates a fresh database and returns its URL. .ci/run installs
    PostgreSQL and sets ACOT_REQUIRE_POSTGRES=1, so there its absence fails instead of skipping."""
    import os
    import pwd
    import shutil
    import signal
    import tempfile

    initdb, server = _postgres_bin("initdb"), _postgres_bin("postgres")
    if not (initdb and server):
        if os.environ.get("ACOT_REQUIRE_POSTGRES"):
            pytest.fail("PostgreSQL is not installed (apt-get install postgresql)")
        pytest.skip("PostgreSQL is not installed (apt-get install postgresql; .ci/run does)")
    import psycopg

    base = tempfile.mkdtemp(prefix="acot-pg-", dir="/tmp")  # 0700; the socket path must stay short
    as_user: list[str] = []
    if os.geteuid() == 0:  # postgres refuses to run as root: its own user, owner of the private directory
        owner = pwd.getpwnam("postgres")
        os.chown(base, owner.pw_uid, owner.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data = os.path.join(base, "data")
    done = subprocess.run([*as_user, initdb, "-D", data, "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    if done.returncode != 0:
        shutil.rmtree(base, ignore_errors=True)
        pytest.fail(f"initdb failed: {done.stderr[-2000:]}")
    log = Path(base, "server.log").open("w")  # noqa: SIM115 (closed at teardown)
    proc = subprocess.Popen(
        [*as_user, server, "-D", data, "-k", base, "-c", "listen_addresses=", "-c", "fsync=off",
         "-c", "max_connections=200"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip

    def stop() -> None:
        # SIGINT is PostgreSQL's fast shutdown; to the group, so it reaches the server under runuser too
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        log.close()
        shutil.rmtree(base, ignore_errors=True)

    url = f"postgresql://postgres@/{{name}}?host={base}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                psycopg.connect(url.format(name="postgres"), connect_timeout=2).close()
                break
            except psycopg.OperationalError:
                if time.time() > deadline or proc.poll() is not None:
                    pytest.fail(f"postgres did not start: {Path(base, 'server.log').read_text()[-2000:]}")
                time.sleep(0.3)
    except BaseException:
        stop()
        raise
    names = iter(range(10**6))

    def database(prefix: str = "db") -> str:
        name = f"{prefix}_{next(names)}"
        with psycopg.connect(url.format(name="postgres"), autocommit=True) as conn:  # no transaction for this
            conn.execute(f"CREATE DATABASE {name}")
        return url.format(name=name)

    yield database
    stop()


def _start_mlflow_server(base, backend: str) -> tuple[str, subprocess.Popen]:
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
        backend,
        "--artifacts-destination",
        str(base / "art"),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    uri = f"http://127.0.0.1:{port}"
    wait_http(uri + "/health", proc, "mlflow server", timeout_s=180)  # a new RDB runs its migrations first
    return uri, proc


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """A tracking server with a sqlite backend and a local artifact store -> its URI."""
    base = tmp_path_factory.mktemp("mlflow")
    uri, proc = _start_mlflow_server(base, f"sqlite:///{base / 'mlflow.db'}")
    yield uri
    proc.terminate()
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def mlflow_server_postgres(tmp_path_factory, postgres):
    """A tracking server on a PostgreSQL backend store (what infra/mlflow deploys) -> its URI."""
    base = tmp_path_factory.mktemp("mlflow_pg")
    uri, proc = _start_mlflow_server(base, postgres("mlflow"))
    yield uri
    proc.terminate()
    proc.wait(timeout=30)

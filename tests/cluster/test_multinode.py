"""Two Ray nodes on this machine (`ray start --head` and a second `ray start --address`, each with its own
CPU): a training with one worker per node (`ray.placement=strict_spread`), the shared-storage check seeing
both nodes, and the check's refusal message."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cluster.test_submit import TINY, VENV_BIN, data  # noqa: F401  (the dataset fixture)
from tests.conftest import free_port, stop_ray_node

pytestmark = pytest.mark.timeout(600)
ROOT = Path(__file__).resolve().parents[2]


def _start(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PATH": f"{VENV_BIN}:{os.environ['PATH']}", "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0"}
    return subprocess.Popen([str(VENV_BIN / "ray"), "start", "--block", "--disable-usage-stats", *args],
                            env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)  # fmt: skip


def _alive_nodes(address: str) -> int:
    code = f"import ray; ray.init(address='{address}', log_to_driver=False); print(sum(n['Alive'] for n in ray.nodes()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return int(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 and out.stdout.strip() else 0


@pytest.fixture(scope="module")
def two_nodes(tmp_path_factory):
    base = tmp_path_factory.mktemp("two_nodes")
    temp = Path("/tmp") / f"acot-2n-{os.getpid()}"
    port = free_port()
    address = f"127.0.0.1:{port}"
    head = _start(["--head", f"--port={port}", f"--ray-client-server-port={free_port()}", "--node-ip-address=127.0.0.1", "--num-cpus=1",
                   "--include-dashboard=false", f"--temp-dir={temp}"], base / "head.log")  # fmt: skip
    procs = [head]
    try:
        deadline = time.time() + 300  # a loaded machine starts raylets slowly
        while _alive_nodes(address) < 1:
            assert head.poll() is None and time.time() < deadline, (base / "head.log").read_text()[-2000:]
            time.sleep(2)
        worker = _start([f"--address={address}", "--node-ip-address=127.0.0.1", "--num-cpus=1"], base / "worker.log")
        procs.append(worker)
        while _alive_nodes(address) < 2:
            assert worker.poll() is None and time.time() < deadline, (base / "worker.log").read_text()[-2000:]
            time.sleep(2)
        yield address
    finally:
        for proc in reversed(procs):
            stop_ray_node(proc)


@pytest.mark.slow  # a second Ray node and a training across both (~2 min)
def test_training_spread_over_two_nodes(two_nodes, data, tmp_path):  # noqa: F811
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "pipelines.cli", "train", *TINY, *data, "ray.num_workers=2",
           "train.global_batch_size=2", f"ray.address={two_nodes}", "ray.placement=strict_spread",
           f"output={out}", f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}"]  # fmt: skip
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "is visible on all 2 nodes" in result.stderr
    assert json.loads((out / "metrics.json").read_text())["num_workers"] == 2


def test_a_run_directory_some_node_cannot_see_is_refused_with_the_fix(tmp_path):
    from acot.cluster.storage import not_shared_message

    message = not_shared_message(tmp_path, ["worker-3 (10.0.0.7)"], 4)
    assert "1 of the cluster's 4 nodes do not see" in message and "worker-3" in message
    assert "output=" in message and "NFS" in message



def _node_loss_run(address: str, out: Path, data_args: list[str], db: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "pipelines.cli", "train", *TINY, *data_args, "train.steps=24",
           "train.checkpoint.every=4", "train.eval_every=24", "ray.num_workers=2", "ray.max_failures=5",
           f"ray.address={address}", "ray.placement=spread", f"output={out}", f"mlflow.tracking_uri=sqlite:///{db}"]  # fmt: skip
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.slow  # a cluster of its own and two trainings, one losing a node (~4 min)
def test_a_training_survives_losing_a_node(data, tmp_path):  # noqa: F811
    """A head without CPUs and two one-CPU nodes: the two training workers sit one on each. Stop one node (its
    whole process group, by pid) mid-run: Ray Train restarts the worker group, which waits for two CPUs; a node
    that joins gives them back, the run resumes from its last checkpoint, ends at the planned step, with the
    final loss of an uninterrupted run."""
    import signal

    temp = Path("/tmp") / f"acot-nl-{os.getpid()}"
    port = free_port()
    address = f"127.0.0.1:{port}"
    node = ["--node-ip-address=127.0.0.1", "--num-cpus=1", f"--address={address}"]
    procs = [_start(["--head", f"--port={port}", f"--ray-client-server-port={free_port()}", "--node-ip-address=127.0.0.1", "--num-cpus=0",
                     "--include-dashboard=false", f"--temp-dir={temp}"], tmp_path / "head.log")]  # fmt: skip
    try:
        deadline = time.time() + 300  # a loaded machine starts raylets slowly
        while _alive_nodes(address) < 1:
            assert time.time() < deadline, (tmp_path / "head.log").read_text()[-2000:]
            time.sleep(2)
        procs.append(_start(node, tmp_path / "a.log"))
        victim = _start(node, tmp_path / "b.log")
        procs.append(victim)
        while _alive_nodes(address) < 3:
            assert time.time() < deadline, "the two worker nodes did not join"
            time.sleep(2)
        reference = _node_loss_run(address, tmp_path / "ref", data, tmp_path / "ref.db")
        assert reference.wait(timeout=400) == 0, reference.stdout.read()[-3000:]
        ref = json.loads((tmp_path / "ref" / "metrics.json").read_text())

        out = tmp_path / "lossy"
        run = _node_loss_run(address, out, data, tmp_path / "lossy.db")
        deadline = time.time() + 300
        while not (out / "checkpoints" / "step_000004").is_dir():
            assert run.poll() is None and time.time() < deadline, run.stdout.read()[-3000:]
            time.sleep(0.5)
        os.killpg(victim.pid, signal.SIGKILL)  # the node's `ray start`, its raylet and its workers
        victim.wait(timeout=30)
        time.sleep(5)
        procs.append(_start(node, tmp_path / "c.log"))  # capacity returns as a new node
        assert run.wait(timeout=400) == 0, run.stdout.read()[-3000:]
        log = run.stdout.read()
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["final_step"] == 24 and metrics["resumes"] >= 1, log[-3000:]
        assert metrics["loss"] == pytest.approx(ref["loss"], abs=1e-4)
    finally:
        for proc in reversed(procs):
            stop_ray_node(proc)

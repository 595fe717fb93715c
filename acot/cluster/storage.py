"""Is a run directory on storage every node of the Ray cluster sees? Checkpoints, the frame cache, the MLflow run
record and a sweep's trials live there; a worker on a node with its own disk would resume from nothing, or
write checkpoints no other node reads. Checked before training: the driver writes a probe file, a task on each
node that can host a worker looks for it."""

from __future__ import annotations

import socket
import uuid
from pathlib import Path

PROBE = ".acot-shared-probe-"


def _look(path: str, token: str) -> tuple[str, bool]:
    p = Path(path)
    return socket.gethostname(), p.is_file() and p.read_text() == token


def check_shared(run_dir: Path, timeout_s: float = 120.0) -> int:
    """-> the number of nodes checked (1: nothing to check). Raises ValueError naming the nodes that do not see
    ``run_dir``'s files, with the fix."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    nodes = [n for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) + n["Resources"].get("GPU", 0)]
    if len(nodes) <= 1:
        return len(nodes)
    run_dir.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    probe = run_dir / f"{PROBE}{token}"
    probe.write_text(token)
    look = ray.remote(num_cpus=0, max_retries=0)(_look)
    try:
        refs = [
            look.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote(
                str(probe), token
            )
            for n in nodes
        ]
        results = ray.get(refs, timeout=timeout_s)
    finally:
        probe.unlink(missing_ok=True)
    blind = sorted({f"{host} ({node['NodeManagerAddress']})" for (host, ok), node in zip(results, nodes) if not ok})
    if blind:
        raise ValueError(not_shared_message(run_dir, blind, len(nodes)))
    return len(nodes)


def not_shared_message(run_dir: Path, blind: list[str], n_nodes: int) -> str:
    return (
        f"the run directory {run_dir} is not shared: {len(blind)} of the cluster's {n_nodes} nodes do not see "
        f"its files ({', '.join(blind)}). Put output= (and sweep.dir=) on storage every node mounts (NFS, EFS, "
        "Filestore, Lustre: /shared in infra/), so checkpoints and resumption work on every node"
    )

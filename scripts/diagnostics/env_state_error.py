"""How well does a trained policy know where the objects are? Held-out error of its environment-state readout.

    .venv/bin/python scripts/diagnostics/env_state_error.py --policy runs/sim/policy \
        --dataset data/lerobot/sim [--benchmark sim] [--val-fraction 0.1] [--seed 0] \
        [--by-distance 0,3,6,10,15,30] [--out metrics/env_state_error.json] \
        [the benchmark overrides the run was trained with]

For a policy trained with `model.conditioning.kind=object_state` (acot/model/conditioning.py) on a dataset
that has `observation.environment_state` (E; on `sim` each moved object's offset from the gripper, 3 numbers
per object slot), runs every frame of the held-out episodes (the training run's split: pass its
`train.data.val_fraction` and `train.seed`) through the prefix and the state head, un-normalises the
prediction, and reports the RMSE per E dimension, per task, in the dataset's units x `--scale` (100: metres
-> cm). Rows of a task whose slot is unused (E is 0 there in every frame, e.g. Lift's second object) are left
out.

`--by-distance EDGES` (in the same units after `--scale`, e.g. cm) also bins every object slot's error by that
object's distance from the gripper, the norm of its own offset (so for offset targets such as `sim`'s
`object_offsets`, slots of `--slot-size` dimensions), a dependence that a per-task RMSE averages away.

This separates perception from control for the closed-loop numbers: the oracle row (E in the state) shows what
a policy with exact positions does; this shows how far from exact the learned estimate is. Readings of it are
in docs/experiments/sim-log.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from acot.data.normalize import Normalizer  # noqa: E402
from acot.model.weights import load_policy  # noqa: E402
from acot.train import data as D  # noqa: E402
from pipelines.cli import compose  # noqa: E402
from pipelines.common import dataset_spec  # noqa: E402


def predict(policy, batch) -> torch.Tensor:  # -> [b, e] normalised
    prefix, cache = policy.encode_prefix(batch["obs"])
    return policy.conditioning.state_head(cache, prefix.mask)


def env_state_error(
    policy_dir: Path,
    dataset: Path,
    spec,
    val_fraction: float,
    seed: int,
    batch: int = 64,
    scale: float = 100.0,
    distance_edges: list[float] | None = None,
    slot_size: int = 3,
) -> dict:
    """-> {"episodes": held-out ids, "per_task": {task: {"frames", "rmse_per_dim"[, "by_distance"]}}}.

    None marks unused dims. ``by_distance`` (with ``distance_edges``): per used object slot, one row per bin
    [lo, hi) of that object's distance from the gripper, with its frames and the slot's RMSE per dimension.
    """
    if distance_edges is not None:
        if len(distance_edges) < 2 or any(b <= a for a, b in zip(distance_edges, distance_edges[1:])):
            raise ValueError(f"--by-distance needs >= 2 increasing edges, got {distance_edges}")
        if slot_size < 1:
            raise ValueError(f"--slot-size must be >= 1, got {slot_size}")
    policy, model_cfg, stats = load_policy(policy_dir)
    if model_cfg.conditioning.kind == "none":
        raise ValueError(f"{policy_dir} has no environment-state readout (model.conditioning.kind=none)")
    policy.eval()
    table = D.EpisodeTable.load(dataset)
    if table.env_state is None:
        raise ValueError(f"{dataset} has no observation.environment_state")
    normalizer = Normalizer.from_stats(stats)
    _, val_eps = D.split_episodes(table.episode_index, val_fraction, seed)
    frames = np.flatnonzero(np.isin(table.episode_index, val_eps))
    data = D.ChunkDataset(
        dataset, spec, model_cfg, normalizer, table, frame_cache=None, augment=None, seed=seed
    )
    collate = D.Collate(model_cfg, seed, 1)
    predictions = []
    with torch.no_grad():
        for start in tqdm(range(0, len(frames), batch), desc="env_state_error", unit="batch"):
            items = collate([data[(int(f), 0)] for f in frames[start : start + batch]])
            predictions.append(normalizer.unnormalize("env_state", predict(policy, items)).numpy())
    truth = table.env_state[frames]
    if distance_edges is not None and truth.shape[1] % slot_size:
        raise ValueError(
            f"environment state of {truth.shape[1]} dims does not split into object slots of --slot-size "
            f"{slot_size}"
        )
    error = (np.concatenate(predictions) - truth) * scale  # [n, e]
    per_task: dict[str, dict] = {}
    for task in np.unique(table.task_index[frames]):
        rows = table.task_index[frames] == task
        used = np.abs(truth[rows]).max(axis=0) > 0
        rmse = np.sqrt((error[rows] ** 2).mean(axis=0))
        per_task[table.tasks[int(task)]] = {
            "frames": int(rows.sum()),
            "rmse_per_dim": [round(float(r), 3) if u else None for r, u in zip(rmse, used)],
        }
        if distance_edges is not None:
            per_task[table.tasks[int(task)]]["by_distance"] = _by_distance(
                truth[rows] * scale, error[rows], used, distance_edges, slot_size
            )
    return {"episodes": [int(e) for e in val_eps], "per_task": per_task}


def _by_distance(
    truth: np.ndarray,  # [n, e] scaled
    error: np.ndarray,  # [n, e] scaled
    used: np.ndarray,  # [e] bool
    edges: list[float],
    slot_size: int,
) -> dict[str, list[dict]]:
    """{"slot k": [{"lo", "hi", "frames", "rmse_per_dim"}]} for every slot with a used dimension."""
    out = {}
    for k in range(truth.shape[1] // slot_size):
        dims = slice(k * slot_size, (k + 1) * slot_size)
        if not used[dims].any():
            continue
        distance = np.linalg.norm(truth[:, dims], axis=1)  # [n]
        rows = []
        for lo, hi in zip(edges, edges[1:]):
            inside = (distance >= lo) & (distance < hi)
            rmse = np.sqrt((error[inside][:, dims] ** 2).mean(axis=0)) if inside.any() else None
            rows.append(
                {
                    "lo": lo,
                    "hi": hi,
                    "frames": int(inside.sum()),
                    "rmse_per_dim": None if rmse is None else [round(float(r), 3) for r in rmse],
                }
            )
        out[f"slot {k}"] = rows
    return out


def _edges(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, e.g. 0,3,6,10, got {text!r}"
        ) from None


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", type=Path, required=True)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--benchmark", default="sim")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--scale", type=float, default=100.0)
    parser.add_argument("--by-distance", type=_edges, default=None, metavar="EDGES")
    parser.add_argument("--slot-size", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the benchmark, as given to training")
    args = parser.parse_args()
    spec = dataset_spec(compose([f"benchmark={args.benchmark}", *args.overrides]))
    result = env_state_error(
        args.policy,
        args.dataset,
        spec,
        args.val_fraction,
        args.seed,
        args.batch,
        args.scale,
        args.by_distance,
        args.slot_size,
    )
    result = {"policy": str(args.policy), **result}
    print(json.dumps(result, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

"""How well does a trained policy know where the objects are? Held-out error of its environment-state readout.

    .venv/bin/python benchmarks/env_state_error.py --policy runs/sim/policy --dataset data/lerobot/sim \
        [--benchmark sim] [--val-fraction 0.1] [--seed 0] [--out metrics/env_state_error.json]

For a policy trained with `model.aux.kind=env_state` or `env_state_token` (acot/model/aux.py) on a dataset that
has `observation.environment_state` (E; on `sim` each moved object's offset from the gripper, 3 numbers per
object slot), runs every frame of the held-out episodes (the training run's split: pass its
`train.data.val_fraction` and `train.seed`) through the prefix and the readout, un-normalises the prediction,
and reports the RMSE per E dimension, per task, in the dataset's units x `--scale` (100: metres -> cm). Rows
of a task whose slot is unused (E is 0 there in every frame, e.g. Lift's second object) are left out.

This separates perception from control for the closed-loop numbers: the oracle row (E in the state) shows what
a policy with exact positions does; this shows how far from exact the learned estimate is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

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
    return policy.aux(prefix.estimate, cache, prefix.mask)


def env_state_error(
    policy_dir: Path,
    dataset: Path,
    spec,
    val_fraction: float,
    seed: int,
    batch: int = 64,
    scale: float = 100.0,
) -> dict:
    """-> {"episodes": held-out ids, "per_task": {task: {"frames", "rmse_per_dim"}}} (None for unused dims)."""
    policy, model_cfg, stats = load_policy(policy_dir)
    if policy.aux is None:
        raise ValueError(f"{policy_dir} has no environment-state readout (model.aux.kind=none)")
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
    return {"episodes": [int(e) for e in val_eps], "per_task": per_task}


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
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    spec = dataset_spec(compose([f"benchmark={args.benchmark}"]))
    result = env_state_error(
        args.policy, args.dataset, spec, args.val_fraction, args.seed, args.batch, args.scale
    )
    result = {"policy": str(args.policy), **result}
    print(json.dumps(result, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

"""Can a vision tower see what a Lift policy needs? A supervised probe on the raw demos' two cameras.

    .venv/bin/python scripts/diagnostics/vision_probe.py --demos data/raw/sim_lift/lift.hdf5

Trains a fresh `small` SigLIP tower per camera (the preset's shape, with SigLIP's patch stem) with an
attention-pooling readout to regress, from the front and wrist images of each frame, what the Lift expert
acts on: the gripper-to-cube offset in x and y, the yaw turn that would align the fingers with the cube's
faces (as sin / cos of 4x the turn, since a square repeats every 90 degrees), and the cube's x and y. Frames
of the last `--val-episodes` demos are held out. Reported per evaluation: RMSE of the offsets in cm, and the
mean absolute error of the yaw turn in degrees, over all held-out frames and over the first 5 frames of each
episode (where the turn is still ahead), next to the mean |turn| that predicting "no turn" would score.

This isolates perception from control: if a tower learns a quantity here in a few hundred supervised steps
but the policy does not act on it after thousands, the action loss is the slow path; if it does not learn it
here either, the policy cannot be expected to. Prints and writes JSON. Readings of this probe are in
docs/experiments/sim-log.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import Tensor, nn  # noqa: E402

from acot.model.presets import get_preset  # noqa: E402
from acot.model.siglip import SigLIP  # noqa: E402
from acot.sim.experts import square_grasp_yaw, yaw_of  # noqa: E402

CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
FIRST_FRAMES = 5


def load_frames(path: Path, episodes: list[str]) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """-> images per camera [n, 3, S, S] in [-1, 1], targets [n, 6], first-frames mask [n]."""
    images: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    targets, first = [], []
    with h5py.File(path, "r") as f:
        for name in episodes:
            obs = f["data"][name]["obs"]
            if "object" not in obs:
                raise ValueError(
                    f"{path}: demo {name} has no obs/object (the probe needs Lift's object state)"
                )
            for c in CAMERAS:
                images[c].append(obs[c][:])
            obj = obs["object"][:]  # Lift: cube_pos (3), cube_quat (4), gripper_to_cube_pos (3)
            eef_quat = obs["robot0_eef_quat"][:]
            turn = np.array([square_grasp_yaw(g, o[3:7]) - yaw_of(g) for g, o in zip(eef_quat, obj)])
            targets.append(
                np.column_stack([obj[:, 7:9] * 100, np.sin(4 * turn), np.cos(4 * turn), obj[:, 0:2] * 100])
            )
            first.append(np.arange(len(obj)) < FIRST_FRAMES)
    to_tensor = lambda a: torch.from_numpy(np.concatenate(a)).permute(0, 3, 1, 2).float() / 127.5 - 1  # noqa: E731
    return (
        {c: to_tensor(v) for c, v in images.items()},
        torch.from_numpy(np.concatenate(targets)).float(),
        torch.from_numpy(np.concatenate(first)),
    )


class Probe(nn.Module):
    """One tower per camera -> one learned query attending over both cameras' tokens -> MLP -> 6 targets."""

    def __init__(self, image_size: int):
        super().__init__()
        vision = get_preset("small").vision
        self.towers = nn.ModuleList(SigLIP(vision, image_size) for _ in CAMERAS)
        self.query = nn.Parameter(torch.randn(1, 1, vision.width) * 0.02)
        self.pool = nn.MultiheadAttention(vision.width, 4, batch_first=True)
        self.head = nn.Sequential(nn.Linear(vision.width, 256), nn.GELU(), nn.Linear(256, 6))

    def forward(self, images: list[Tensor]) -> Tensor:  # each [b, 3, S, S] -> [b, 6]
        tokens = torch.cat([tower(x) for tower, x in zip(self.towers, images)], dim=1)  # [b, 2p, w]
        pooled = self.pool(self.query.expand(len(tokens), -1, -1), tokens, tokens)[0][:, 0]
        return self.head(pooled)


def errors(pred: Tensor, target: Tensor, first: Tensor) -> dict[str, float]:
    turn = lambda v: torch.atan2(v[:, 2], v[:, 3]) / 4  # noqa: E731
    yaw_err = ((turn(pred) - turn(target) + np.pi / 4) % (np.pi / 2) - np.pi / 4).abs().rad2deg()
    no_turn = turn(target).abs().rad2deg()
    rmse = ((pred - target) ** 2).mean(0).sqrt()
    return {
        "gripper_to_cube_xy_cm": [round(float(v), 3) for v in rmse[:2]],
        "cube_xy_cm": [round(float(v), 3) for v in rmse[4:]],
        "yaw_turn_err_deg": round(float(yaw_err.mean()), 2),
        "yaw_turn_err_deg_first_frames": round(float(yaw_err[first].mean()), 2),
        "no_turn_err_deg_first_frames": round(float(no_turn[first].mean()), 2),
    }


def probe(train: tuple, val: tuple, args: argparse.Namespace) -> list[dict]:
    torch.manual_seed(args.seed)
    (train_images, train_y, _), (val_images, val_y, val_first) = train, val
    mean, std = train_y.mean(0), train_y.std(0).clamp(min=1e-6)
    model = Probe(train_images[CAMERAS[0]].shape[-1])
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, betas=(0.9, 0.95))
    gen = torch.Generator().manual_seed(args.seed)
    rows, start = [], time.perf_counter()
    for step in range(1, args.steps + 1):
        idx = torch.randint(len(train_y), (args.batch_size,), generator=gen)
        loss = F.mse_loss(model([train_images[c][idx] for c in CAMERAS]), (train_y[idx] - mean) / std)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % args.eval_every == 0 or step == args.steps:
            with torch.no_grad():
                pred = model([val_images[c] for c in CAMERAS]) * std + mean
            # "stem": the tower's (SigLIP's patch stem), the key earlier outputs compared stems by
            row = {"stem": "patch", "step": step, "seconds": round(time.perf_counter() - start, 1)}
            row.update(errors(pred, val_y, val_first))
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demos", type=Path, required=True, help="a Lift demo file (acot collect output)")
    parser.add_argument("--val-episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    if not args.demos.is_file():
        raise SystemExit(
            f"--demos {args.demos}: no such file; collect one with `acot collect benchmark=sim_lift`"
        )
    torch.set_num_threads(args.threads)
    with h5py.File(args.demos, "r") as f:
        names = sorted(f["data"], key=lambda n: int(n.rsplit("_", 1)[-1]))
    if not 0 < args.val_episodes < len(names):
        raise SystemExit(f"--val-episodes must be in [1, {len(names) - 1}] for {len(names)} demos")
    train = load_frames(args.demos, names[: -args.val_episodes])
    val = load_frames(args.demos, names[-args.val_episodes :])
    rows = probe(train, val, args)
    if args.output is not None:
        args.output.write_text(json.dumps({"demos": str(args.demos), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

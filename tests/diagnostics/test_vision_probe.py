"""scripts/diagnostics/vision_probe.py: its yaw error wraps like a square, and it runs end to end on a tiny demo file."""

import argparse
import importlib.util
from pathlib import Path

import h5py
import numpy as np
import torch
from scipy.spatial.transform import Rotation

spec = importlib.util.spec_from_file_location(
    "vision_probe", Path(__file__).resolve().parents[2] / "scripts" / "diagnostics" / "vision_probe.py"
)
vision_probe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(vision_probe)


def _targets(turn_deg):
    turn = np.deg2rad(np.asarray(turn_deg, dtype=np.float64))
    y = np.zeros((len(turn), 6))
    y[:, 2], y[:, 3] = np.sin(4 * turn), np.cos(4 * turn)
    return torch.tensor(y, dtype=torch.float32)


def test_yaw_error_is_modulo_a_quarter_turn():
    target = _targets([10.0, -30.0, 40.0])
    first = torch.tensor([True, True, False])
    same = vision_probe.errors(_targets([10.0 + 90.0, -30.0 - 90.0, 40.0]), target, first)
    assert same["yaw_turn_err_deg"] < 1e-3
    off = vision_probe.errors(_targets([20.0, -20.0, -40.0]), target, first)  # 40 vs -40: 10 degrees apart
    assert off["yaw_turn_err_deg"] == np.float32(10.0).round(2)
    assert off["no_turn_err_deg_first_frames"] == 20.0  # |10| and |-30| averaged


def test_probe_runs_on_a_tiny_demo_file(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "lift.hdf5"
    with h5py.File(path, "w") as f:
        for i in range(3):
            obs = f.create_group(f"data/demo_{i}/obs")
            for cam in vision_probe.CAMERAS:
                obs[cam] = rng.integers(0, 255, (6, 64, 64, 3), dtype=np.uint8)
            cube_quat = Rotation.from_euler("z", rng.uniform(-1, 1, (6, 1))).as_quat()
            obs["object"] = np.column_stack([rng.normal(size=(6, 3)), cube_quat, rng.normal(size=(6, 3))])
            obs["robot0_eef_quat"] = Rotation.from_euler("x", np.full((6, 1), np.pi)).as_quat()
    names = ["demo_0", "demo_1", "demo_2"]
    train, val = vision_probe.load_frames(path, names[:2]), vision_probe.load_frames(path, names[2:])
    assert train[0]["agentview_image"].shape == (12, 3, 64, 64) and train[1].shape == (12, 6)
    assert val[2].sum() == vision_probe.FIRST_FRAMES
    args = argparse.Namespace(seed=0, lr=1e-3, steps=2, eval_every=1, batch_size=4)
    rows = vision_probe.probe(train, val, args)
    assert [r["step"] for r in rows] == [1, 2] and np.isfinite(rows[-1]["yaw_turn_err_deg"])
    assert {r["stem"] for r in rows} == {"patch"}

"""Raw HDF5 -> LeRobot v3 conversion: LIBERO and sim mappings, parallel shards, atomic output, clear errors."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from acot.data.convert import ConvertConfig, convert
from acot.data.qa import validate_dataset
from acot.data.spec import ACTION, STATE, DatasetSpec, FeatureMap

LIBERO = DatasetSpec(name="libero", image_size=(32, 32))  # defaults are LIBERO's conventions


def write_libero_file(path: Path, instruction: str, lengths=(24, 30), size=32, seed=0, idle_tail=0):
    """A file in the layout of LIBERO's released demos (images stored upside down)."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction, "problem_name": "x"})
        data.attrs["bddl_file_name"] = "libero_spatial/x.bddl"
        data.attrs["env_args"] = json.dumps({"env_name": "Libero", "type": 1, "env_kwargs": {}})
        data.attrs["total"] = int(sum(lengths))
        for i, t in enumerate(lengths):
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = t
            actions = rng.uniform(-0.5, 0.5, (t, 7)).astype(np.float64)
            actions[:, 6] = np.where(np.arange(t) < t // 2, -1.0, 1.0)
            if idle_tail:
                actions[-idle_tail:] = actions[-idle_tail - 1]
            demo["actions"] = actions
            demo["dones"] = np.eye(1, t, t - 1, dtype=np.uint8)[0]
            demo["rewards"] = demo["dones"][()]
            obs = demo.create_group("obs")
            img = np.zeros((t, size, size, 3), np.uint8)
            img[:, :4, :, 0] = (
                255  # a red band at the top of the *stored* image, i.e. the bottom of the scene
            )
            obs["agentview_rgb"] = img
            obs["eye_in_hand_rgb"] = img
            obs["ee_pos"] = rng.standard_normal((t, 3))
            obs["ee_ori"] = rng.standard_normal((t, 3))
            obs["gripper_states"] = rng.standard_normal((t, 2))
            obs["joint_states"] = rng.standard_normal((t, 7))
            if idle_tail:
                for k in ("ee_pos", "ee_ori", "gripper_states", "joint_states"):
                    obs[k][-idle_tail:] = obs[k][-idle_tail - 1]
    return path


def _load(root, repo_id="local/libero"):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def test_libero_mapping_single_file(tmp_path):
    raw = write_libero_file(tmp_path / "a.hdf5", "put the bowl on the plate")
    report = convert(raw, tmp_path / "out", LIBERO, ConvertConfig(repo_id="local/libero", workers=1))
    assert report["episodes"] == 2 and report["frames"] == 54
    ds = _load(tmp_path / "out")
    assert ds.num_episodes == 2 and ds.fps == LIBERO.fps
    item = ds[0]
    assert item["task"] == "put the bowl on the plate"
    front = item["observation.images.front"]  # [3, h, w] float in [0, 1]
    # rotated 180 degrees: the red band moved from the top rows to the bottom rows
    assert front[0, -3:].mean() > 0.8 and front[0, :3].mean() < 0.2
    assert item[STATE].shape == (8,) and item[ACTION].shape == (7,)
    with h5py.File(raw) as f:
        np.testing.assert_allclose(item[STATE][:3].numpy(), f["data/demo_0/obs/ee_pos"][0], atol=1e-6)
        np.testing.assert_allclose(item[ACTION].numpy(), f["data/demo_0/actions"][0], atol=1e-6)
    assert validate_dataset(tmp_path / "out", LIBERO, progress=False).ok


def test_parallel_conversion_of_many_files(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    texts = ["open the drawer", "close the drawer", "push the plate"]
    for i, text in enumerate(texts):
        write_libero_file(raw / f"task{i}.hdf5", text, lengths=(20,), seed=i)
    report = convert(raw, tmp_path / "out", LIBERO, ConvertConfig(repo_id="local/libero", workers=2))
    assert report["files"] == 3 and report["episodes_per_task"] == {t: 1 for t in texts}
    ds = _load(tmp_path / "out")
    assert ds.num_episodes == 3
    assert [ds[i * 20]["task"] for i in range(3)] == texts  # sorted file order is kept
    assert not list(tmp_path.glob("*.partial"))


def test_state_from_joints_and_idle_tail_trim(tmp_path):
    raw = write_libero_file(tmp_path / "a.hdf5", "x", lengths=(60,), idle_tail=30)
    spec = DatasetSpec(
        name="libero",
        image_size=(32, 32),
        trim_idle_tail=True,
        features=FeatureMap(state_keys=("joint_states", "gripper_states")),
    )
    report = convert(raw, tmp_path / "out", spec, ConvertConfig(repo_id="local/libero", workers=1))
    assert 0 < report["trimmed_frames"] <= 30
    ds = _load(tmp_path / "out")
    assert ds[0][STATE].shape == (9,) and len(ds) == 60 - report["trimmed_frames"]


def test_environment_state_is_padded_to_one_width_and_has_statistics(tmp_path):
    """Tasks with different objects (widths 4 and 6) share one zero-padded observation.environment_state."""
    from acot.data.stats import compute_stats, lerobot_episode_source
    from acot.train.data import EpisodeTable

    raw = tmp_path / "raw"
    raw.mkdir()
    for i, width in enumerate((4, 6)):
        path = write_libero_file(raw / f"task{i}.hdf5", f"task {i}", lengths=(14,), seed=i)
        with h5py.File(path, "a") as f:
            f["data/demo_0/obs/object"] = np.arange(14 * width, dtype=np.float64).reshape(14, width) + i
    fm = FeatureMap(env_state_keys=("object",), env_state_dim=7)
    spec = DatasetSpec(name="libero", image_size=(32, 32), features=fm)
    convert(raw, tmp_path / "out", spec, ConvertConfig(repo_id="local/libero", workers=1))
    table = EpisodeTable.load(tmp_path / "out")
    assert table.env_state.shape == (28, 7)
    np.testing.assert_array_equal(table.env_state[:14, :4], np.arange(56).reshape(14, 4))
    np.testing.assert_array_equal(table.env_state[:14, 4:], 0)  # the narrower task is padded
    np.testing.assert_array_equal(table.env_state[14:, :6], np.arange(84).reshape(14, 6) + 1)
    stats = compute_stats(lerobot_episode_source(tmp_path / "out", spec.chunk))
    assert stats["env_state"]["count"] == 28 and len(stats["env_state"]["mean"]) == 7
    np.testing.assert_allclose(stats["env_state"]["mean"], table.env_state.mean(0), rtol=1e-6)
    assert validate_dataset(tmp_path / "out", spec, progress=False).ok

    too_narrow = DatasetSpec(
        name="libero", image_size=(32, 32), features=FeatureMap(env_state_keys=("object",), env_state_dim=5)
    )
    with pytest.raises(ValueError, match="env_state_dim to at least 6"):
        convert(raw, tmp_path / "narrow", too_narrow, ConvertConfig(repo_id="local/libero", workers=1))
    with pytest.raises(ValueError, match="env_state_dim"):
        FeatureMap(env_state_keys=("object",))


def test_missing_key_names_file_demo_and_key(tmp_path):
    raw = write_libero_file(tmp_path / "a.hdf5", "x", lengths=(12,))
    spec = DatasetSpec(
        name="libero", image_size=(32, 32), features=FeatureMap(state_keys=("ee_pos", "eef_vel"))
    )
    with pytest.raises(ValueError, match=r"a\.hdf5:demo_0.*'eef_vel'"):
        convert(raw, tmp_path / "out", spec, ConvertConfig(repo_id="local/libero", workers=1))
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob("*.partial")), "a failed conversion must leave nothing behind"


def test_refuses_to_overwrite_and_small_images(tmp_path):
    raw = write_libero_file(tmp_path / "a.hdf5", "x", lengths=(12,))
    (tmp_path / "out").mkdir()
    with pytest.raises(ValueError, match="overwrite"):
        convert(raw, tmp_path / "out", LIBERO, ConvertConfig(repo_id="local/libero", workers=1))
    with pytest.raises(ValueError, match="too small"):
        convert(raw, tmp_path / "o2", DatasetSpec(name="l", image_size=(16, 16)), ConvertConfig(workers=1))
    with pytest.raises(ValueError, match="no .hdf5"):
        convert(tmp_path / "nothing", tmp_path / "o3", LIBERO, ConvertConfig(workers=1))


def _small_object_frames(t: int, size: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 4x4 px red square drifting by sub-pixel steps over a textured table -> (frames [t, s, s, 3], centres)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(90, 140, (size, size, 3)).astype(np.float64)
    yy, xx = np.mgrid[:size, :size] + 0.5
    centres = np.stack([30 + 0.15 * np.arange(t), 28 + 0.1 * np.arange(t)], 1)
    frames = []
    for cy, cx in centres:  # antialiased: each pixel covered by the fraction of it inside the square
        cover = np.clip(2.5 - np.abs(yy - cy), 0, 1) * np.clip(2.5 - np.abs(xx - cx), 0, 1)
        frames.append(base * (1 - cover[..., None]) + np.array([185, 60, 72]) * cover[..., None])
    return np.stack(frames).round().astype(np.uint8), centres


def _red_centroid(image: np.ndarray) -> np.ndarray:
    w = np.clip(image[..., 0].astype(float) - (image[..., 1].astype(float) + image[..., 2]) / 2 - 40, 0, None)
    yy, xx = np.mgrid[: image.shape[0], : image.shape[1]]
    return np.array([(yy * w).sum(), (xx * w).sum()]) / w.sum()


def test_sim_video_settings_keep_a_small_object_where_it_is(tmp_path):
    """64 px cameras: the codec settings the project ships for `sim` must not move a 4x4 px object.

    LeRobot's default (AV1 4:2:0, crf 30) moved the Lift cube's centroid by ~0.8 px on the real demos, a
    seventh of its 6 px placement range; the policy then learns from where the codec drew the cube.
    """
    import yaml

    shipped = yaml.safe_load((Path(__file__).parents[2] / "configs" / "config.yaml").read_text())["convert"]
    frames, _ = _small_object_frames(24)
    raw = write_libero_file(tmp_path / "a.hdf5", "lift the red cube", lengths=(24,), size=64)
    with h5py.File(raw, "r+") as f:
        f["data/demo_0/obs/agentview_rgb"][...] = frames
    spec = DatasetSpec(name="x", image_size=(64, 64), features=FeatureMap(image_fix="none"))
    errors = {}
    for name, options in {"shipped": shipped, "lerobot default": {}}.items():
        cfg = ConvertConfig(
            repo_id="local/x", workers=1, **{k: v for k, v in options.items() if k != "workers"}
        )
        convert(raw, tmp_path / name, spec, cfg)
        ds = _load(tmp_path / name, "local/x")
        decoded = [
            (ds[i]["observation.images.front"].permute(1, 2, 0).numpy() * 255).round() for i in range(24)
        ]
        errors[name] = max(np.abs(_red_centroid(d) - _red_centroid(f)).max() for d, f in zip(decoded, frames))
    assert errors["shipped"] < 0.25, errors  # measured 0.14 px max here (AV1 default: 0.54)
    assert errors["lerobot default"] > 2 * errors["shipped"], errors  # what the setting is for

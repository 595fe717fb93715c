"""Chunks read through LeRobot's delta_timestamps, and exact stats streamed from a real LeRobot dataset."""

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from acot.data.chunks import chunk_delta_timestamps, episode_chunks, split_window
from acot.data.normalize import Normalizer
from acot.data.spec import ACTION, STATE, ChunkSpec, DatasetSpec
from acot.data.stats import compute_stats, lerobot_episode_source
from tests.data.lerobot_fixtures import make_lerobot_dataset, synthetic_episode

CHUNK = ChunkSpec(action_horizon=4, ref_horizon=5, ref_stride=3)  # span 13 > the 9-frame episode below


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    spec = DatasetSpec(name="t", image_size=(32, 32), chunk=CHUNK)
    episodes = [synthetic_episode(spec, length=n, seed=i) for i, n in enumerate((20, 9, 31))]
    root = make_lerobot_dataset(tmp_path_factory.mktemp("ds") / "root", spec, episodes)
    return spec, root, episodes


def test_delta_timestamps_give_the_reference_chunks(dataset, monkeypatch, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path))
    spec, root, episodes = dataset
    ds = LeRobotDataset("acot/test", root=root, delta_timestamps=chunk_delta_timestamps(CHUNK, spec.fps))
    starts = np.cumsum([0] + [len(e[ACTION]) for e in episodes])
    for ep, episode in enumerate(episodes):
        ref = episode_chunks(episode[ACTION], CHUNK)
        for t in (0, len(episode[ACTION]) - 2, len(episode[ACTION]) - 1):  # interior-ish, last frames
            item = ds[int(starts[ep] + t)]
            out = split_window(item[ACTION], item[f"{ACTION}_is_pad"], CHUNK)
            for key in ref:
                np.testing.assert_allclose(
                    out[key].numpy(), ref[key][t], atol=1e-6, err_msg=f"{key} ep{ep} t{t}"
                )


def test_stats_stream_equals_numpy(dataset):
    spec, root, episodes = dataset
    stats = compute_stats(lerobot_episode_source(root, CHUNK), bins=8, max_exact=16)
    actions = np.concatenate([e[ACTION] for e in episodes]).astype(np.float64)
    state = np.concatenate([e[STATE] for e in episodes]).astype(np.float64)
    coarse = np.concatenate(
        [(c := episode_chunks(e[ACTION], CHUNK))["coarse_actions"][~c["coarse_is_pad"]] for e in episodes]
    ).astype(np.float64)
    for key, full in (("actions", actions), ("state", state), ("coarse_actions", coarse)):
        np.testing.assert_allclose(stats[key]["mean"], full.mean(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(stats[key]["std"], full.std(0), rtol=1e-9, atol=1e-12)
        for q in ("01", "99"):
            np.testing.assert_array_equal(stats[key][f"q{q}"], np.quantile(full, int(q) / 100, axis=0))
        assert stats[key]["count"] == len(full)
    # the stream really read every row of the parquet files
    rows = sum(pq.ParquetFile(p).metadata.num_rows for p in (root / "data").glob("*/*.parquet"))
    assert stats["actions"]["count"] == rows


@pytest.mark.parametrize("mode", ["zscore", "quantile"])
def test_normalizer_roundtrip_and_scale(dataset, mode):
    spec, root, episodes = dataset
    stats = compute_stats(lerobot_episode_source(root, CHUNK))
    norm = Normalizer.from_stats(stats, mode=mode)
    x = np.concatenate([e[ACTION] for e in episodes])
    y = norm.normalize("actions", x)
    np.testing.assert_allclose(norm.unnormalize("actions", y), x, atol=1e-5)
    if mode == "zscore":
        np.testing.assert_allclose(y.mean(0), 0, atol=1e-4)
        np.testing.assert_allclose(y.std(0), 1, atol=1e-3)
    else:
        assert np.all(np.quantile(y, 0.01, axis=0) >= -1 - 1e-4)
    t = norm.normalize("actions", torch.from_numpy(x))
    np.testing.assert_allclose(t.numpy(), y, atol=1e-6)
    with pytest.raises(ValueError, match="dims"):
        norm.normalize("actions", x[:, :3])
    with pytest.raises(ValueError, match="mode"):
        Normalizer.from_stats(stats, mode="minmax")


def test_constant_dimension_passes_through():
    norm = Normalizer.from_stats({"actions": {"mean": [1.0, 0.0], "std": [0.0, 2.0]}})
    np.testing.assert_allclose(norm.normalize("actions", np.array([[1.0, 4.0]])), [[0.0, 2.0]])


def test_fingerprint_follows_the_content_not_the_place(dataset, tmp_path):
    """The digest training's resume check and `acot check` use: a copy elsewhere has the same one; new
    statistics (metadata bytes, even at the same size) or a resized data file give another."""
    import shutil

    from acot.data.fingerprint import fingerprint

    _, root, _ = dataset
    copy = tmp_path / "elsewhere" / "root"
    shutil.copytree(root, copy)
    first = fingerprint(copy)
    assert fingerprint(root) == first
    stats = copy / "meta" / "stats.json"
    text = stats.read_text()
    digit = next(c for c in text if c.isdigit())
    stats.write_text(text.replace(digit, str((int(digit) + 1) % 10), 1))  # same size, other bytes
    second = fingerprint(copy)
    assert second != first
    data = next((copy / "data").rglob("*.parquet"))
    data.write_bytes(data.read_bytes() + b"\0")
    assert fingerprint(copy) not in (first, second)

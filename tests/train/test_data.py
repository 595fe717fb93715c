"""The input pipeline: cached == decoded, layout-invariant sampling, episode split, augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acot.data.normalize import Normalizer
from acot.data.stats import load_stats
from acot.model.config import model_config_from_dict
from acot.train import data as D
from acot.train.config import AugmentConfig, BatchLayout
from acot.train.frame_cache import cache_bytes, open_frame_cache
from tests.train.conftest import MODEL


@pytest.fixture(scope="module")
def parts(dataset, spec, tmp_path_factory):
    root, stats = dataset
    model = model_config_from_dict(MODEL)
    table = D.EpisodeTable.load(root)
    cache = open_frame_cache(root, tmp_path_factory.mktemp("cache"), model.image_keys)
    norm = Normalizer.from_stats(load_stats(stats))
    return root, model, table, cache, norm


def test_frame_cache_and_decoding_give_identical_samples(parts, spec):
    root, model, table, cache, norm = parts
    cached = D.ChunkDataset(root, spec, model, norm, table, frame_cache=cache, augment=None, seed=0)
    decoded = D.ChunkDataset(root, spec, model, norm, table, frame_cache=None, augment=None, seed=0)
    assert cache_bytes(root, model.image_keys) == sum(a.nbytes for a in cache.values())
    for index in (0, 29, 30, 57, len(table) - 1):  # episode starts and ends (padded windows)
        a, b = cached[(index, 0)], decoded[(index, 0)]
        assert a.keys() == b.keys() and a["task"] == b["task"]
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                torch.testing.assert_close(value, b[key], msg=f"{key} at frame {index}")
    last = cached[(29, 0)]
    assert last["action_is_pad"][1:].all() and not last["action_is_pad"][0]


def test_cache_is_reused_and_rebuilt_when_the_dataset_changes(parts, tmp_path):
    root, model, *_ = parts
    open_frame_cache(root, tmp_path, model.image_keys)
    stamp = (tmp_path / f"{model.image_keys[0]}.npy").stat().st_mtime_ns
    open_frame_cache(root, tmp_path, model.image_keys)
    assert (tmp_path / f"{model.image_keys[0]}.npy").stat().st_mtime_ns == stamp
    (tmp_path / "manifest.json").write_text('{"fingerprint": "stale"}')
    open_frame_cache(root, tmp_path, model.image_keys)
    assert (tmp_path / f"{model.image_keys[0]}.npy").stat().st_mtime_ns != stamp


def test_sampler_partitions_each_global_batch_the_same_way_for_any_layout():
    frames = np.arange(100, 150)

    def global_batches(world, cap):
        layout = BatchLayout.derive(8, world, cap)
        per_rank = [
            list(D.StepSampler(frames, layout, r, seed=3, start_step=0, steps=10)) for r in range(world)
        ]
        steps = []
        for s in range(10):
            items = []
            for r in range(world):
                items += sum(per_rank[r][s * layout.accumulation : (s + 1) * layout.accumulation], [])
            steps.append(sorted(items, key=lambda x: x[1]))
        return steps

    one = global_batches(1, None)
    assert one == global_batches(2, None) == global_batches(2, 2) == global_batches(4, 1)
    keys = [k for step in one for _, k in step]
    assert keys == list(range(80))  # every stream position once, in order
    first_epoch = [f for step in one[:7] for f, _ in step][:50]
    assert sorted(first_epoch) == list(frames)  # an epoch is a permutation of the training frames


def test_sampler_resumes_mid_stream():
    layout = BatchLayout.derive(4, 1, 2)
    full = list(D.StepSampler(np.arange(30), layout, 0, seed=0, start_step=0, steps=8))
    resumed = list(D.StepSampler(np.arange(30), layout, 0, seed=0, start_step=5, steps=8))
    assert resumed == full[5 * 2 :]


def test_task_sampling_gives_each_task_an_equal_share_for_any_layout():
    # task 0 owns 90 of 100 frames: uniform over frames it would fill 90% of the batches
    frames, tasks = np.arange(100), np.r_[np.zeros(90, int), np.ones(10, int)]
    weights = D.task_weights(tasks)
    assert np.isclose(weights[tasks == 0].sum(), weights[tasks == 1].sum())

    def drawn(world, start=0):
        layout = BatchLayout.derive(20, world, None)
        per_rank = [list(D.StepSampler(frames, layout, r, 0, start, 50, weights)) for r in range(world)]
        return sorted((k, f) for rank in per_rank for batch in rank for f, k in batch)

    one = drawn(1)
    assert one == drawn(2)  # the same stream whatever the worker count
    assert drawn(1, start=30) == one[30 * 20 :]  # and resumes mid-stream
    share = np.mean([tasks[f] for _, f in one])
    assert 0.45 < share < 0.55  # task 1: ~half of 1000 draws instead of 10%


def test_episode_split_is_seeded_and_disjoint():
    eps = np.repeat(np.arange(20), 5)
    train, val = D.split_episodes(eps, 0.1, seed=0)
    assert len(val) == 2 and not set(train) & set(val) and len(train) + len(val) == 20
    assert (D.split_episodes(eps, 0.1, seed=0)[1] == val).all()
    assert any((D.split_episodes(eps, 0.1, seed=s)[1] != val).any() for s in range(1, 5))
    with pytest.raises(ValueError, match="holds out all"):
        D.split_episodes(np.arange(1), 0.5, seed=0)


def test_augmentation_is_keyed_and_spares_wrist_geometry(parts, spec):
    root, model, table, cache, norm = parts
    plain = D.ChunkDataset(root, spec, model, norm, table, frame_cache=cache, augment=None, seed=0)
    colour_only = AugmentConfig(brightness=0.0, contrast=0.0, saturation=0.0)
    geo = D.ChunkDataset(root, spec, model, norm, table, frame_cache=cache, augment=colour_only, seed=0)
    full = D.ChunkDataset(root, spec, model, norm, table, frame_cache=cache, augment=AugmentConfig(), seed=0)
    front, wrist = model.image_keys
    ref = plain[(10, 0)]
    warped = geo[(10, 5)]
    assert (warped[front] - ref[front]).abs().max() > 0.1  # crop + rotation moved pixels
    torch.testing.assert_close(warped[wrist], ref[wrist])  # the wrist camera keeps its geometry
    torch.testing.assert_close(full[(10, 5)][front], full[(10, 5)][front])  # same key, same draw
    assert not torch.equal(full[(10, 5)][front], full[(10, 6)][front])
    assert (full[(10, 5)][wrist] - ref[wrist]).abs().max() > 0  # colour jitter on all cameras
    torch.testing.assert_close(full[(10, 5)]["actions"], ref["actions"])  # targets untouched


def test_collate_builds_observation_and_keyed_flow_draws(parts, spec):
    root, model, table, cache, norm = parts
    ds = D.ChunkDataset(root, spec, model, norm, table, frame_cache=cache, augment=AugmentConfig(), seed=0)
    batch = D.Collate(model, seed=0, noise_draws=3)([ds[(i, i)] for i in (3, 40, 41)])
    obs = batch["obs"]
    assert obs.images[model.image_keys[0]].shape == (3, 3, model.image_size, model.image_size)
    assert obs.state.shape == (3, model.state_dim) and obs.tokenized_prompt.shape == (3, model.max_token_len)
    assert batch["actions"].shape == (3, model.action_horizon, model.action_dim)
    assert batch["noise"].shape == (9, model.action_horizon, model.action_dim) and batch["time"].shape == (9,)
    assert ((batch["time"] > 0) & (batch["time"] <= 1)).all()
    alone = D.flow_draws([40], 0, model, 3)  # a sample's draws depend on its key only
    torch.testing.assert_close(alone["noise"], batch["noise"][3:6])
    assert "feed_noise" not in batch["extras"]


def test_the_feed_noise_is_a_keyed_draw_that_leaves_the_flow_draws_unchanged():
    """object_state's feed noise comes with the flow draws, one [e] draw per observation keyed like them,
    so the train step draws nothing from the global RNG (exact resume; the same noise with 1 or 2 workers)."""
    guide = model_config_from_dict(
        {**MODEL, "conditioning": {"kind": "object_state", "env_state_dim": 3, "feed_noise": 0.4}}
    )
    plain = model_config_from_dict(MODEL)
    keys = [5, 17, 903]
    draws = D.flow_draws(keys, 0, guide, 2)
    assert draws["extras"]["feed_noise"].shape == (3, 3)
    for name in ("noise", "coarse_noise", "time"):
        torch.testing.assert_close(draws[name], D.flow_draws(keys, 0, plain, 2)[name])
    torch.testing.assert_close(
        D.flow_draws([17], 0, guide, 2)["extras"]["feed_noise"], draws["extras"]["feed_noise"][1:2]
    )
    assert not torch.allclose(  # seeded
        D.flow_draws(keys, 1, guide, 2)["extras"]["feed_noise"], draws["extras"]["feed_noise"]
    )
    quiet = model_config_from_dict({**MODEL, "conditioning": {"kind": "object_state", "env_state_dim": 3}})
    assert "feed_noise" not in D.flow_draws(keys, 0, quiet, 2)["extras"]  # no noise configured: nothing drawn


def test_state_dropout_masks_a_keyed_fraction_of_state_tokens(parts, spec):
    root, model, table, cache, norm = parts
    plain = D.ChunkDataset(root, spec, model, norm, table, frame_cache=cache, augment=AugmentConfig(), seed=0)
    drop = D.ChunkDataset(
        root, spec, model, norm, table, frame_cache=cache, augment=AugmentConfig(), seed=0, state_dropout=0.5
    )
    assert "observation.state_mask" not in plain[(3, 0)]
    keep = [bool(drop[(3, k)]["observation.state_mask"]) for k in range(200)]
    assert 70 < sum(keep) < 130  # ~half of the samples solve the step from the cameras alone
    assert keep == [bool(drop[(3, k)]["observation.state_mask"]) for k in range(200)]  # keyed, not random
    # its own random stream: the images of a run with state dropout are those of a run without it
    torch.testing.assert_close(drop[(3, 7)][model.image_keys[0]], plain[(3, 7)][model.image_keys[0]])
    batch = D.Collate(model, seed=0, noise_draws=1)([drop[(3, k)] for k in range(8)])
    assert batch["obs"].state_mask.tolist() == keep[:8]


def test_state_dropout_needs_the_continuous_state_token(parts, spec):
    root, model, table, cache, norm = parts
    discrete = model_config_from_dict({**MODEL, "state_mode": "discrete", "max_token_len": 64})
    with pytest.raises(ValueError, match="use state_mode=continuous or train.data.state_dropout=0"):
        D.ChunkDataset(
            root, spec, discrete, norm, table, frame_cache=cache, augment=None, seed=0, state_dropout=0.1
        )
    # a model without state (LIBERO's convention) trains with the shared default: nothing to drop
    stateless = model_config_from_dict({**MODEL, "state_mode": "none"})
    ds = D.ChunkDataset(
        root, spec, stateless, norm, table, frame_cache=cache, augment=None, seed=0, state_dropout=0.2
    )
    assert D.Collate(stateless, seed=0, noise_draws=1)([ds[(3, k)] for k in range(4)])["obs"].state is None


def test_camera_partners_share_the_task_not_the_episode(dataset):
    root, _ = dataset
    table = D.EpisodeTable.load(root)  # 4 episodes x 30 frames; tasks alternate (episodes 0, 2 and 1, 3)
    picks = D.validation_picks(np.arange(len(table)), 12)
    partners = D.camera_partners(picks, table)
    assert set(partners) == set(picks.tolist())
    for f, p in partners.items():
        assert table.episode_index[p] != table.episode_index[f]
        assert table.task_index[p] == table.task_index[f]
        assert abs(p % 30 - f % 30) <= 11  # the nearest progress among the picks of the other episode
    # A task held out in one episode only lends from another task; a single frame keeps its own images.
    only = np.array([5, 40])  # episodes 0 and 1: different tasks
    assert D.camera_partners(only, table) == {5: 40, 40: 5}
    assert D.camera_partners(np.array([7]), table) == {7: 7}
    # Ranks split the same picks: together they cover every pick exactly once.
    shares = [D.validation_batches(picks, 2, rank, 2) for rank in range(2)]
    covered = sorted(f for share in shares for batch in share for f, _ in batch)
    assert covered == sorted(picks.tolist())

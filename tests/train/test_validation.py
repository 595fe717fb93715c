"""Validation metrics: the camera-reliance probe tells a policy that reads its cameras from one that cannot."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.data.normalize import Normalizer
from acot.data.stats import load_stats
from acot.model.config import model_config_from_dict
from acot.model.policy import ACoTPolicy
from acot.train import data as D
from acot.train.validation import validation_metrics
from tests.train.conftest import MODEL, train_config


@pytest.fixture()
def parts(dataset, spec):
    """(validation samples of the tiny dataset, their collate, the normaliser, a fresh tiny policy)."""
    root, stats = dataset
    model = model_config_from_dict(MODEL)
    norm = Normalizer.from_stats(load_stats(stats))
    table = D.EpisodeTable.load(root)
    ds = D.ChunkDataset(root, spec, model, norm, table, frame_cache=None, augment=None, seed=0)
    torch.manual_seed(0)
    return ds, D.Collate(model, seed=1, noise_draws=1), norm, ACoTPolicy(model).eval()


def test_camera_reliance_is_zero_exactly_when_images_cannot_reach_the_actions(parts, spec):
    ds, collate, norm, policy = parts
    batches = [collate([ds[(f, i)] for i, f in enumerate(frames)]) for frames in ([0, 35, 70, 105], [15, 50])]
    cfg = train_config()

    metrics = validation_metrics(policy, batches, spec, norm, cfg, None)
    assert metrics["val/camera_reliance"] != 0.0  # random weights: the images move the loss (a little)
    assert metrics["val/ear_camera_reliance"] != 0.0  # and the EAR's

    with torch.no_grad():  # no path from the pixels to the prefix: swapping images changes nothing
        policy.vlm.projector.weight.zero_()
        policy.vlm.projector.bias.zero_()
    blind = validation_metrics(policy, batches, spec, norm, cfg, None)
    assert blind["val/camera_reliance"] == 0.0
    assert blind["val/ear_camera_reliance"] == 0.0
    assert blind["val/action_flow"] > 0


def test_camera_reliance_uses_the_partner_images_when_given(parts, spec):
    ds, collate, norm, policy = parts
    batch = collate([ds[(f, i)] for i, f in enumerate([0, 35, 70])])
    cfg = train_config()
    own = validation_metrics(policy, [{**batch, "partner_obs": batch["obs"]}], spec, norm, cfg, None)
    assert own["val/camera_reliance"] == 0.0  # lending a frame its own images changes nothing
    # other episodes of the same tasks; the fixture draws the same images at the same frame index, so later ones
    lent = collate([ds[(f, i)] for i, f in enumerate([75, 110, 25])])
    other = validation_metrics(policy, [{**batch, "partner_obs": lent["obs"]}], spec, norm, cfg, None)
    assert other["val/camera_reliance"] != 0.0
    assert other["val/action_flow"] == own["val/action_flow"]


def test_keypoint_flatness_is_one_for_flat_heatmaps_and_lower_for_peaked_ones(dataset, spec):
    """val/keypoint_flatness flags the stuck state (keypoints at the centre whatever the image), is absent
    without keypoints and ignores masked cameras."""
    root, stats = dataset
    conditioning = {
        "kind": "object_state",
        "env_state_dim": 3,
        "keypoints": 4,
        "keypoint_channels": 8,
        "keypoint_temperature": 2.0,
    }
    model = model_config_from_dict({**MODEL, "conditioning": conditioning})
    norm = Normalizer.from_stats(load_stats(stats))
    # The fixture dataset has no observation.environment_state: read its frames with the plain model and
    # hand the conditioning a (normalised) environment state of zeros, the batch extra it trains on.
    ds = D.ChunkDataset(
        root,
        spec,
        model_config_from_dict(MODEL),
        norm,
        D.EpisodeTable.load(root),
        frame_cache=None,
        augment=None,
        seed=0,
    )
    torch.manual_seed(0)
    policy = ACoTPolicy(model).eval()
    samples = [{**ds[(f, i)], "env_state": torch.zeros(3)} for i, f in enumerate([0, 35, 70])]
    batch = D.Collate(model, seed=1, noise_draws=1)(samples)
    cfg = train_config()
    fresh = validation_metrics(policy, [batch], spec, norm, cfg, None)["val/keypoint_flatness"]
    assert 0.3 < fresh < 0.95  # standardized heatmaps start peaked (tests/model/test_conditioning.py)

    keypoints = policy.vlm.vision.keypoints
    images = batch["obs"].images[model.image_keys[0]]
    expected = keypoints.flatness(images).mean().item()
    one_camera = {
        k: v if k == model.image_keys[0] else torch.zeros_like(v) for k, v in batch["obs"].image_masks.items()
    }
    masked = {**batch, "obs": dataclasses.replace(batch["obs"], image_masks=one_camera)}
    assert validation_metrics(policy, [masked], spec, norm, cfg, None)[
        "val/keypoint_flatness"
    ] == pytest.approx(expected)

    with torch.no_grad():  # constant heatmaps: every keypoint's softmax is flat
        keypoints.features[-1].weight.zero_()
    assert validation_metrics(policy, [batch], spec, norm, cfg, None)[
        "val/keypoint_flatness"
    ] == pytest.approx(1.0)
    plain = ACoTPolicy(model_config_from_dict(MODEL)).eval()
    plain_batch = {**batch, "extras": {}}  # the plain model reads no batch extras (and refuses stray ones)
    assert "val/keypoint_flatness" not in validation_metrics(plain, [plain_batch], spec, norm, cfg, None)

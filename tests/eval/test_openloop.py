"""Open-loop scores on a tiny LeRobot dataset, against an oracle and a biased policy."""

import numpy as np
import pytest

from acot.data.spec import ActionSpace, ChunkSpec, DatasetSpec, FeatureMap
from acot.eval.openloop import OpenLoopConfig, evaluate_openloop, held_out_episodes
from tests.data.lerobot_fixtures import make_lerobot_dataset

SPEC = DatasetSpec(
    "openloop",
    fps=10,
    image_size=(32, 32),
    use_state=True,
    chunk=ChunkSpec(action_horizon=4, ref_horizon=2, ref_stride=2),
    features=FeatureMap(cameras={"agentview_rgb": "front"}, image_fix="none"),
    action_space=ActionSpace(kind="absolute_joint", dim=3, low=(-1,) * 3, high=(1,) * 3, gripper_index=2),
)


class ReplayPolicy:
    """Returns the recorded chunk of the frame it is shown (found by its state), plus a fixed bias."""

    def __init__(self, root, bias):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset("local/x", root=root)
        self.states = np.stack([np.asarray(ds[i]["observation.state"]) for i in range(len(ds))])
        self.actions = np.stack([np.asarray(ds[i]["action"]) for i in range(len(ds))])
        self.episode = np.array([int(ds[i]["episode_index"]) for i in range(len(ds))])
        self.bias = np.asarray(bias, np.float32)
        self.prompts = []

    def infer_batch(self, observations, seeds):
        out = []
        for obs in observations:
            assert obs["observation.images.front"].dtype == np.uint8
            assert obs["observation.images.front"].shape == (32, 32, 3)
            self.prompts.append(obs["prompt"])
            i = int(np.argmin(np.abs(self.states - obs["observation.state"]).sum(axis=1)))
            idx = [min(i + k, np.flatnonzero(self.episode == self.episode[i])[-1]) for k in range(4)]
            out.append({"actions": self.actions[idx] + self.bias})
        return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_lerobot_dataset(tmp_path_factory.mktemp("ol") / "ds", SPEC, num_episodes=4, length=12)


def test_oracle_scores_perfectly(dataset):
    policy = ReplayPolicy(dataset, [0, 0, 0])
    m = evaluate_openloop(policy, dataset, SPEC, OpenLoopConfig(episodes=(1, 3), stride=3, batch_size=3))
    assert m["episodes"] == [1, 3] and m["frames"] == 8
    assert m["mse"] == pytest.approx(0, abs=1e-10) and m["chunk_start_l2"] == pytest.approx(0, abs=1e-6)
    assert m["gripper_accuracy"] == 1.0
    assert set(policy.prompts) <= {"pick up the red cube", "put the can into the bin on the left"}


def test_bias_shows_per_dimension_and_flips_the_gripper(dataset):
    m = evaluate_openloop(
        ReplayPolicy(dataset, [0.5, 0, 5.0]), dataset, SPEC, OpenLoopConfig(episodes=(0,), stride=2)
    )
    np.testing.assert_allclose(m["mse_per_dim"], [0.25, 0, 25.0], atol=1e-5)
    np.testing.assert_allclose(m["chunk_start_mse_per_dim"], [0.25, 0, 25.0], atol=1e-5)
    assert m["gripper_accuracy"] < 1.0  # every "open" (-1) became "closed"


def test_default_episodes_are_the_training_split(dataset):
    from acot.train.data import split_episodes

    _, val = split_episodes(np.arange(4), 0.25, seed=3)
    assert held_out_episodes(dataset, OpenLoopConfig(val_fraction=0.25, split_seed=3)) == val.tolist()

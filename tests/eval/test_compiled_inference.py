"""The compiled denoising step (serve.inference.compile): the same chunks as eager, compiled once at load,
never again per request (inductor builds C++ here: about a minute on 2 cores)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from acot.eval.policy_runner import InferenceConfig, PolicyRunner
from acot.model.config import model_config_from_dict
from acot.model.policy import ACoTPolicy
from acot.model.sampler import compiled_velocity, graph_count
from acot.model.weights import save_policy
from tests.train.conftest import MODEL

STATS = {
    "state": {"mean": np.zeros(8), "std": np.ones(8)},
    "actions": {"mean": np.zeros(7), "std": np.ones(7)},
    "coarse_actions": {"mean": np.zeros(7), "std": np.ones(7)},
}


def _request(runner: PolicyRunner, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    obs = {k: rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for k in runner.cfg.image_keys}
    obs["observation.state"] = rng.standard_normal(8).astype(np.float32)
    obs["prompt"] = "lift the red cube"
    return obs


@pytest.mark.timeout(900)
def test_compiled_runner_matches_eager_and_compiles_once(tmp_path):
    from pipelines.cli import compose
    from pipelines.common import dataset_spec

    spec = dataset_spec(compose(["benchmark=sim"]))
    torch.manual_seed(0)
    cfg = dataclasses.replace(model_config_from_dict({**MODEL, "image_size": 32}), variant="ear_iar")
    policy_dir = save_policy(tmp_path / "policy", ACoTPolicy(cfg), cfg, STATS)
    eager = PolicyRunner.from_dir(policy_dir, spec, InferenceConfig(device="cpu"))
    compiled = PolicyRunner.from_dir(policy_dir, spec, InferenceConfig(device="cpu", compile="default"))
    graphs = graph_count()
    assert graphs >= 2  # the warm-up compiled both streams (EAR, action) at batch 1
    for seed in range(3):  # new images, state and noise of the same shapes: no recompilation
        want, got = eager.infer(_request(eager, seed), seed=seed), compiled.infer(_request(eager, seed), seed=seed)
        np.testing.assert_allclose(got["actions"], want["actions"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got["coarse_actions"], want["coarse_actions"], rtol=1e-5, atol=1e-5)
    assert graph_count() == graphs


def test_graphs_mode_needs_cuda_and_modes_are_checked():
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs a CUDA device"):
            compiled_velocity(lambda x: x, "graphs")
    with pytest.raises(ValueError, match="compile"):
        InferenceConfig(compile="fast")
    with pytest.raises(ValueError, match="warmup_batches"):
        InferenceConfig(warmup_batches=(0,))
    assert compiled_velocity(lambda x: x, "none") is None


def test_the_model_runs_on_one_policy_thread_with_the_callers_thread_count(tmp_path):
    """Kernels ran several times slower when called from a thread other than the one that ran them first (the
XX
    torch thread count."""
    import threading

    from pipelines.cli import compose
    from pipelines.common import dataset_spec

    spec = dataset_spec(compose(["benchmark=sim"]))
    torch.manual_seed(0)
    cfg = dataclasses.replace(model_config_from_dict({**MODEL, "image_size": 32}), variant="baseline")
    runner = PolicyRunner.from_dir(save_policy(tmp_path / "p", ACoTPolicy(cfg), cfg, STATS), spec,
                                   InferenceConfig(device="cpu"))  # fmt: skip
    seen = []
    sample = runner.model.sample_actions

    def recording(*args, **kwargs):
        seen.append((threading.current_thread().name, torch.get_num_threads(), torch.is_grad_enabled()))
        return sample(*args, **kwargs)

    runner.model.sample_actions = recording
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        first = runner.infer(_request(runner, 0), seed=0)
        result = {}
        caller = threading.Thread(target=lambda: result.update(out=runner.infer(_request(runner, 0), seed=0)))
        caller.start()
        caller.join()
    finally:
        torch.set_num_threads(before)
    assert len(seen) == 2 and seen[0][0] == seen[1][0] and seen[0][0].startswith("acot-policy")
    assert seen[0][1] == 1 and not seen[0][2]  # the caller's thread count; no autograd
    np.testing.assert_array_equal(first["actions"], result["out"]["actions"])

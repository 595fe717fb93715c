"""The orbax reader on checkpoints written here (tensorstore, as orbax writes them), and openpi's norm stats."""

from __future__ import annotations

import json

import ml_dtypes
import numpy as np
import pytest
import torch

from acot.model.orbax import OrbaxParams, is_orbax_checkpoint
from pipelines.import_checkpoint import openpi_norm_stats
from tests.model.orbax_writer import write_orbax

STACK = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)


@pytest.mark.parametrize("ocdbt", [True, False], ids=["ocdbt", "per-leaf"])
def test_reads_leaves_and_layer_slices(tmp_path, ocdbt):
    write_orbax(tmp_path / "params", {("llm", "layers", "w"): STACK, ("head", "bias"): np.ones(3, np.float32)},
                ocdbt=ocdbt)  # fmt: skip
    params = OrbaxParams(tmp_path)  # a step directory holding params/
    assert params.keys() == [("head", "bias"), ("llm", "layers", "w")]
    assert params.shape(("llm", "layers", "w")) == (2, 3, 4)
    assert torch.equal(params.read(("llm", "layers", "w")), torch.from_numpy(STACK))
    assert torch.equal(params.read(("llm", "layers", "w"), 1), torch.from_numpy(STACK[1]))
    with pytest.raises(KeyError, match="llm/nope"):
        params.read(("llm", "nope"))


def test_strips_nnx_value_suffix_and_keeps_bfloat16(tmp_path):
    bf16 = (np.arange(6, dtype=np.float32) / 3).astype(ml_dtypes.bfloat16)
    write_orbax(tmp_path, {("x", "kernel"): bf16}, suffix=("value",))  # a train checkpoint's nnx.State leaves
    params = OrbaxParams(tmp_path)
    assert params.keys() == [("x", "kernel")] and params.dtype(("x", "kernel")) == "bfloat16"
    tensor = params.read(("x", "kernel"))
    assert tensor.dtype == torch.bfloat16
    assert torch.equal(tensor.float(), torch.from_numpy(bf16.astype(np.float32)))


def test_not_a_checkpoint_is_a_clear_error(tmp_path):
    assert not is_orbax_checkpoint(tmp_path)
    with pytest.raises(FileNotFoundError, match="not an orbax params checkpoint"):
        OrbaxParams(tmp_path)
    (tmp_path / "_METADATA").write_text(json.dumps({"tree_metadata": {}}))
    assert is_orbax_checkpoint(tmp_path)
    with pytest.raises(ValueError, match="lists no arrays"):
        OrbaxParams(tmp_path)


def test_openpi_norm_stats_become_ours(tmp_path):
    stats = {"state": {"mean": [0.0, 1.0], "std": [1.0, 2.0], "q01": [-1, -1], "q99": [1, 3]},
             "actions": {"mean": [0.5], "std": [0.25], "q01": [0.0], "q99": [1.0]}}  # fmt: skip
    path = tmp_path / "norm_stats.json"
    path.write_text(json.dumps({"norm_stats": stats}))
    ours = openpi_norm_stats(path)
    assert ours["state"] == stats["state"] and ours["actions"] == stats["actions"]
    assert ours["coarse_actions"] == stats["actions"]  # the coarse trajectory subsamples the same actions
    path.write_text(json.dumps({"norm_stats": {"state": stats["state"]}}))
    with pytest.raises(ValueError, match="actions"):
        openpi_norm_stats(path)

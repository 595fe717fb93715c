"""Parity with the official JAX ACoT-VLA (benchmarks/parity_official.py) and the import of its checkpoints.

Each harness run builds the official model from ../shared/reference/acot-official/src in the JAX venv
(scripts/jax_venv.sh creates it when missing and caches it outside the repo), so these tests need that source
and the package registry once; they never skip: a missing reference or venv fails with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest
import torch

from acot.model.official import OFFICIAL_IMAGE_KEYS, import_acot, load_official
from acot.model.official_rules import acot_rules
from acot.model.orbax import OrbaxParams
from acot.model.policy import ACoTPolicy
from acot.model.weights import load_policy
from tests.model.orbax_writer import write_orbax

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(900)

CASES = {  # name -> harness arguments
    "baseline": ["--variant", "baseline"],
    "ear": ["--variant", "ear"],
    "iar": ["--variant", "iar", "--extractor", "downsample"],
    "ear_iar-downsample": ["--variant", "ear_iar", "--extractor", "downsample"],
    "ear_iar-queries": ["--variant", "ear_iar", "--extractor", "queries"],
    "ear_iar-pooling": ["--variant", "ear_iar", "--extractor", "pooling"],
    "pi05": ["--model", "pi05", "--variant", "baseline"],
}


def run(command: list[str], timeout: float) -> subprocess.CompletedProcess:
    """A command in its own session, its output read to the end; its whole group is killed if it overruns
    or the test fails."""
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            start_new_session=True)  # fmt: skip
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(command, proc.returncode, out, None)


@pytest.fixture(scope="session")
def jax_python() -> str:
    result = run(["bash", "scripts/jax_venv.sh"], timeout=900)
    assert result.returncode == 0, f"scripts/jax_venv.sh failed:\n{result.stdout[-4000:]}"
    return result.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="session")
def harness(jax_python, tmp_path_factory):
    """name -> (exit code, result JSON, output, the official side's directory), each run once."""
    done: dict[str, tuple] = {}

    def get(name: str, *extra: str) -> tuple:
        key = " ".join((name, *extra))
        if key not in done:
            work = tmp_path_factory.mktemp(name)
            command = [sys.executable, "benchmarks/parity_official.py", *CASES[name], *extra, "--jax-python",
                       jax_python, "--workdir", str(work / "official"), "--output", str(work / "parity.json")]  # fmt: skip
            result = run(command, timeout=600)
            payload = json.loads((work / "parity.json").read_text()) if (work / "parity.json").is_file() else None
            done[key] = (result.returncode, payload, result.stdout, work / "official")
        return done[key]

    return get


@pytest.mark.parametrize("name", list(CASES))
def test_matches_the_official_model(harness, name):
    code, payload, output, _ = harness(name)
    assert code == 0 and payload is not None and payload["passed"], output
    rows = payload["outputs"]
    expected = {"prefix_tokens", "prefix_keys", "prefix_values", "agp_tokens", "agp_cond", "loss_total",
                "loss_action_per_sample", "sample_actions"}  # fmt: skip
    if "ear" in name:
        expected |= {"loss_ear_per_sample", "sample_coarse_actions"}
    if "iar" in name:
        expected |= {"iar_features", "prefix_keys_padded", "prefix_values_padded"}
    assert set(rows) == expected
    assert all(r["max_rel"] <= 1e-4 and r["scale"] > 0 for r in rows.values()), rows
    # every parameter is accounted for: the same count on both sides, less what the variant never reads
    params = payload["parameters"]
    assert params["acot_only"] == []
    assert params["official"] - params["official_unused"] == params["acot"]
    assert (params["official_unused"] > 0) == (name in ("baseline", "iar"))  # their unused coarse expert


def test_harness_fails_on_a_deviation(harness):
    """acot's own default (padded prefix tokens left out of the IAR) is not the official computation: the
    harness must see it, in the IAR features and everything after them, and nowhere before."""
    code, payload, output, _ = harness("iar", "--acot-defaults")
    assert code == 1 and not payload["passed"], output
    rows = payload["outputs"]
    assert rows["iar_features"]["max_rel"] > 1e-2 and rows["sample_actions"]["max_rel"] > 1e-3
    assert rows["prefix_keys"]["max_rel"] <= 1e-4 and rows["prefix_tokens"]["max_rel"] <= 1e-4


def _observation(io: dict, policy_cfg):
    from acot.model.observation import Observation

    keys = policy_cfg.image_keys
    return Observation(
        images={k: torch.from_numpy(io[f"image.{k}"]).permute(0, 3, 1, 2).contiguous() for k in keys},
        image_masks={k: torch.from_numpy(io[f"image_mask.{k}"]) for k in keys},
        tokenized_prompt=torch.from_numpy(io["tokenized_prompt"]).long(),
        tokenized_prompt_mask=torch.from_numpy(io["tokenized_prompt_mask"]),
    )


def test_import_checkpoint_round_trips(harness, tmp_path):
    """`acot import-checkpoint` on the checkpoint the official code wrote: the policy directory it writes
    samples the official chunk and coarse trajectory from the same noise, and carries openpi's statistics."""
    *_, official = harness("ear_iar-downsample")
    stats = {"state": {"mean": [0.0] * 8, "std": [1.0] * 8}, "actions": {"mean": [0.1] * 8, "std": [2.0] * 8}}
    (official / "assets" / "sim").mkdir(parents=True)
    (official / "assets" / "sim" / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    out = tmp_path / "policy"
    result = run([sys.executable, "-m", "pipelines.cli", "import-checkpoint", str(official / "params"),
                  "--output", str(out), "--max-token-len", "12"], timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stdout
    policy, cfg, norm_stats = load_policy(out)
    assert cfg.variant == "ear_iar" and cfg.image_keys == OFFICIAL_IMAGE_KEYS and cfg.iar.extractor == "downsample"
    assert (cfg.iar.mask_padding, cfg.flow.mask_padded_steps, cfg.flow.time_precision) == (False, False, "float32")
    assert norm_stats["coarse_actions"] == stats["actions"] and norm_stats["state"] == stats["state"]
    report = json.loads((out / "import_report.json").read_text())
    assert report["counts"]["missing"] == report["counts"]["unexpected"] == 0 and report["counts"]["loaded"] > 400
    io = dict(np.load(official / "io.npz"))
    sampled = policy.eval().sample_actions(
        _observation(io, cfg), noise=torch.from_numpy(io["sample_noise"]),
        coarse_noise=torch.from_numpy(io["sample_coarse_noise"]),
    )  # fmt: skip
    for name, ours in (("sample_actions", sampled["actions"]), ("sample_coarse_actions", sampled["coarse_actions"])):
        reference = torch.from_numpy(io[name])
        assert (ours - reference).abs().max() <= 1e-4 * reference.abs().max(), name


def _copy(official: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(official / "params", tmp_path / "params"))


def test_unknown_missing_and_mis_shaped_tensors_are_named(harness, tmp_path):
    *_, official = harness("ear_iar-downsample")
    shapes = {"max_token_len": 12}
    # an extra leaf: unexpected, unless allowed
    params = write_orbax(_copy(official, tmp_path / "extra"), {("extra", "kernel"): np.ones((2, 2), np.float32)})
    with pytest.raises(ValueError, match=r"unexpected \(1\): extra/kernel"):
        import_acot(str(params), **shapes)
    _, _, report = import_acot(str(params), allow=("unexpected",), **shapes)
    assert report.unexpected == ["extra/kernel"]
    # a leaf gone: our parameter it fed is missing, unless allowed (then it keeps its init)
    params = _copy(official, tmp_path / "gone")
    meta = json.loads((params / "_METADATA").read_text())
    dropped = [k for k in meta["tree_metadata"] if "'action_out_proj', 'bias'" in k]
    assert len(dropped) == 1
    del meta["tree_metadata"][dropped[0]]
    (params / "_METADATA").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"missing \(1\): action_head.out_proj.bias"):
        import_acot(str(params), **shapes)
    _, _, report = import_acot(str(params), allow=("missing",), **shapes)
    assert report.missing == ["action_head.out_proj.bias"]
    # a model of another shape: mis-shaped, named with both shapes
    reader = OrbaxParams(official / "params")
    _, cfg, _ = import_acot(str(official / "params"), **shapes)
    other = replace(cfg, action_dim=9, state_dim=9)
    with pytest.raises(ValueError, match=r"(?s)shape_mismatch.*action_head.in_proj.weight', \(64, 8\), \(64, 9\)"):
        load_official(ACoTPolicy(other), reader, acot_rules(other), "acot")
    report = load_official(ACoTPolicy(other), reader, acot_rules(other), "acot", allow=("shape_mismatch",))
    assert {m[0] for m in report.mismatched} >= {"action_head.in_proj.weight", "ear.head.out_proj.bias"}


def test_bfloat16_checkpoint_loads_into_float32_and_bfloat16(harness, tmp_path):
    *_, official = harness("ear_iar-downsample")
    source = OrbaxParams(official / "params")
    leaves = {k: source.read(k).numpy().astype(ml_dtypes.bfloat16) for k in source}
    bf16 = write_orbax(tmp_path / "params", leaves)
    fp32_model, _, _ = import_acot(str(official / "params"), max_token_len=12)
    for dtype in (torch.float32, torch.bfloat16):
        model, _, report = import_acot(str(bf16), max_token_len=12, dtype=dtype)
        assert not report.missing and not report.unexpected
        for name, p in model.named_parameters():
            assert p.dtype == dtype
            assert torch.equal(p.float(), fp32_model.get_parameter(name).bfloat16().float()), name


def test_model_init_reads_openpi_pi05(harness):
    """`model.init` takes openpi's orbax pi0.5 as it is (the harness's pi05 case checks the numbers)."""
    from acot.model.presets import parity
    from acot.train.loop import check_init

    *_, official = harness("pi05")
    check_init(replace(parity(), init=str(official / "params")))  # the pre-flight check of `acot train`
    from acot.model.official import init_from_openpi

    acot_checkpoint = harness("ear_iar-downsample")[3] / "params"
    with pytest.raises(ValueError, match="ACoT-VLA checkpoint"):
        init_from_openpi(ACoTPolicy(parity()), str(acot_checkpoint))

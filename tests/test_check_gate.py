"""`acot check` (can this machine run an external benchmark's stages) and `acot gate` (run the stage, or write
placeholders that say why it was skipped, which no acot command takes for a result)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from pipelines.cli import main


def _lerobot_dir(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text('{"fps": 10}')
    (root / "data").mkdir()
    (root / "data" / "file-000.parquet").write_bytes(b"x" * 10)
    return root


def _check(tmp_path: Path, *overrides: str) -> dict:
    out = tmp_path / "check.json"
    assert main(["check", f"output={out}", *overrides]) == 0
    return json.loads(out.read_text())


def test_a_real_robot_dataset_that_is_there_is_available(tmp_path):
    root = _lerobot_dir(tmp_path / "ds")
    verdict = _check(tmp_path, "benchmark=agibot_g1", f"dataset={root}", "check.eval=openloop")
    assert verdict["available"] and verdict["missing"] == [] and verdict["eval"] == "openloop"
    first = verdict["dataset_fingerprint"]
    (root / "data" / "file-001.parquet").write_bytes(b"y")  # new data: a new verdict, so DVC reruns the chain
    second = _check(tmp_path, "benchmark=agibot_g1", f"dataset={root}", "check.eval=openloop")["dataset_fingerprint"]
    assert second != first
    (root / "meta" / "info.json").write_text('{"fps": 20}')  # same size, other metadata: its bytes count
    assert _check(tmp_path, "benchmark=agibot_g1", f"dataset={root}", "check.eval=openloop")["dataset_fingerprint"] != second


def test_what_is_missing_is_listed_with_the_fix(tmp_path, capsys):
    not_lerobot = tmp_path / "raw"
    not_lerobot.mkdir()
    verdict = _check(tmp_path, "benchmark=agibot_g1", f"dataset={not_lerobot}", "check.eval=openloop",
                     f"model.init={tmp_path / 'pi05'}")  # fmt: skip
    assert not verdict["available"]
    assert any("no meta/info.json" in m and "acot convert" in m for m in verdict["missing"])
    assert any("model.init=" in m and "pi0.5" in m for m in verdict["missing"])
    assert "agibot_g1: stages skipped, placeholders written" in capsys.readouterr().out
    absent = _check(tmp_path, "benchmark=agibot_g1", f"dataset={tmp_path / 'nope'}", "check.eval=openloop")
    assert any("does not exist" in m for m in absent["missing"]) and absent["dataset_fingerprint"] is None


def test_a_closed_loop_benchmark_needs_its_simulator_in_its_venv(tmp_path, monkeypatch):
    root = _lerobot_dir(tmp_path / "ds")
    monkeypatch.delenv("ACOT_LIBERO_PYTHON", raising=False)
    here = _check(tmp_path, "benchmark=libero", f"dataset={root}")
    assert any("libero is not importable here" in m for m in here["missing"])
    # the data are there: validate / stats / train run here, only the closed-loop evaluation is skipped
    assert here["missing_for"]["train"] == [] and here["missing_for"]["eval"] == here["missing"]
    python = f"rollout.env.python={sys.executable}"  # an interpreter without LIBERO
    assert any("cannot import libero" in m for m in _check(tmp_path, "benchmark=libero", f"dataset={root}", python)["missing"])
    fake = tmp_path / "site" / "libero"  # a LIBERO that imports: the benchmark is available
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    monkeypatch.setenv("PYTHONPATH", str(fake.parent))
    monkeypatch.setenv("ACOT_LIBERO_PYTHON", sys.executable)  # the rollout config's default interpreter
    assert _check(tmp_path, "benchmark=libero", f"dataset={root}")["available"]
    gone = _check(tmp_path, "benchmark=libero", f"dataset={root}", f"rollout.env.python={tmp_path / 'no-python'}")
    assert any("does not exist" in m for m in gone["missing"])


def test_the_sim_suite_needs_nothing_but_a_real_robot_cannot_roll_out(tmp_path):
    root = _lerobot_dir(tmp_path / "ds")
    assert _check(tmp_path, "benchmark=sim", f"dataset={root}")["available"]
    robot = _check(tmp_path, "benchmark=agibot_g1", f"dataset={root}", "check.eval=rollout")
    assert any("open loop" in m for m in robot["missing"])


def test_a_closed_gate_writes_placeholders_that_no_command_takes_for_a_result(tmp_path, capsys):
    verdict = tmp_path / "check.json"
    missing = ["no data here"]
    verdict.write_text(json.dumps({"benchmark": "libero", "available": False, "missing": missing,
                                   "missing_for": {"train": missing, "eval": missing}}))  # fmt: skip
    policy, metrics = tmp_path / "run" / "policy", tmp_path / "train.json"
    assert main(["gate", str(verdict), f"{policy}/", str(metrics), "--", "train", "benchmark=libero"]) == 0
    assert "acot train: libero skipped: no data here" in capsys.readouterr().err
    record = json.loads((policy / "SKIPPED.json").read_text())
    assert record == {"skipped": True, "benchmark": "libero", "stage": "train", "reason": "libero skipped: no data here"}
    assert json.loads(metrics.read_text())["skipped"] is True
    from pipelines.gate import placeholder_reason

    assert placeholder_reason(policy) == placeholder_reason(metrics) == "libero skipped: no data here"
    assert placeholder_reason(verdict) is None  # a real JSON file
    assert main(["rollout", "benchmark=sim", f"policy={policy}", f"output={tmp_path / 'r.json'}"]) == 2
    assert "is the placeholder of a skipped DVC stage, not a result: libero skipped" in capsys.readouterr().err
    assert main(["train", f"dataset={tmp_path}", f"stats={metrics}", f"output={tmp_path / 'r'}"]) == 2
    assert f"stats={metrics} is the placeholder" in capsys.readouterr().err


def test_an_open_gate_runs_the_command_and_returns_its_status(tmp_path, capsys):
    verdict = tmp_path / "check.json"
    verdict.write_text(json.dumps({"benchmark": "sim", "available": True, "missing": [],
                                   "missing_for": {"train": [], "eval": []}}))  # fmt: skip
    assert main(["gate", str(verdict), f"{tmp_path / 'out'}/", "--", "model-info", "model=tiny"]) == 0
    assert '"total_params"' in capsys.readouterr().out and not (tmp_path / "out").exists()
    assert main(["gate", str(verdict), "--", "rollout", "benchmark=sim"]) == 2  # the command's own error


@pytest.mark.parametrize(
    "args, message",
    [
        (["x.json", "train"], "usage: acot gate"),
        (["--", "train"], "usage: acot gate"),
        (["missing.json", "--", "train"], "acot check` writes it"),
    ],
)
def test_gate_usage_errors(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["gate", *args]) == 2
    assert message in capsys.readouterr().err


def test_a_machine_with_the_data_but_not_the_simulator_trains_and_skips_the_evaluation(tmp_path, capsys):
    missing = ["closed-loop evaluation: no LIBERO venv"]
    verdict = tmp_path / "check.json"
    verdict.write_text(json.dumps({"benchmark": "libero", "available": False, "missing": missing,
                                   "missing_for": {"train": [], "eval": missing}}))  # fmt: skip
    args = ["--", "model-info", "model=tiny"]
    assert main(["gate", "--needs", "train", str(verdict), f"{tmp_path / 'a'}/", *args]) == 0  # it runs
    assert '"total_params"' in capsys.readouterr().out and not (tmp_path / "a").exists()
    assert main(["gate", str(verdict), str(tmp_path / "eval.json"), *args]) == 0  # --needs eval by default
    assert "no LIBERO venv" in capsys.readouterr().err and (tmp_path / "eval.json").is_file()

"""sweep.archive: what a study's records copy holds, and what it leaves out (acot/sweep/archive.py)."""

from __future__ import annotations

import os

import pytest

from acot.sweep.archive import export


def _study(root):
    files = {
        "study.journal": b'{"op_code": 0}\n{"op_code": 5}\n{"op_co',  # a trial mid-append
        "sweep.log": b"trial 0 started\n",
        "sweep.lock": b"pid 1\n",
        "report/summary.md": b"| trial |\n",
        "report/best.yaml": b"recipe: sim\n",
        "report/history.png": b"\x89PNG",
        "trial_0/trial.json": b"{}",
        "trial_0/eval.json": b'{"success_rate": 1.0}',
        "trial_0/trial.log": b"a long console log\n",
        "trial_0/run/metrics.json": b'{"final_step": 8}',
        "trial_0/run/config.yaml": b"train: {}\n",
        "trial_0/run/policy/model.safetensors": b"weights",
        "trial_0/run/checkpoints/step_8/model.safetensors": b"weights",
        "trial_0/rollout/episodes.jsonl": b"{}\n",
    }
    for name, data in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)
    return root


def test_records_copied_large_files_left_out(tmp_path):
    study = _study(tmp_path / "sweeps" / "s")
    dest = tmp_path / "docs" / "s"
    written = export(study, dest)
    kept = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert kept == [
        "report/best.yaml",
        "report/summary.md",
        "study.journal",
        "sweep.log",
        "trial_0/eval.json",
        "trial_0/run/config.yaml",
        "trial_0/run/metrics.json",
        "trial_0/trial.json",
    ]
    assert sorted(written) == sorted(dest / k for k in kept)
    # the journal up to its last whole line: a resumed study never reads half a record
    assert (dest / "study.journal").read_bytes() == b'{"op_code": 0}\n{"op_code": 5}\n'


def test_a_second_export_writes_only_what_changed(tmp_path):
    study = _study(tmp_path / "sweeps" / "s")
    dest = tmp_path / "archive"
    export(study, dest)
    with (study / "study.journal").open("ab") as f:
        f.write(b'de": 6}\n')
    (study / "trial_1").mkdir()
    (study / "trial_1" / "trial.json").write_bytes(b'{"n": 1}')
    (study / "trial_0" / "eval.json").unlink()  # an archive only grows
    (dest / "report" / ".summary.md.tmp123").write_bytes(b"half")  # an export killed between write and rename
    assert sorted(export(study, dest)) == [dest / "study.journal", dest / "trial_1" / "trial.json"]
    assert (dest / "study.journal").read_bytes().endswith(b'{"op_code": 6}\n')
    assert (dest / "trial_0" / "eval.json").is_file()
    assert not (dest / "report" / ".summary.md.tmp123").exists()
    assert export(study, dest) == []


def test_bad_places_are_refused(tmp_path):
    study = _study(tmp_path / "s")
    with pytest.raises(ValueError, match="inside the study directory"):
        export(study, study / "archive")
    with pytest.raises(ValueError, match="inside the study directory"):
        export(study, study)
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(ValueError, match="writable"):
            export(study, locked / "s")

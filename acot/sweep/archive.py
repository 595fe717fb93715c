"""A study's small records copied to a second place (``sweep.archive=<dir>``), e.g. a directory in git.

A study's directory (``sweeps/<study>/``) lives on the machine that ran it, together with its policies and
checkpoints; when that machine is gone, so is the study. The records that say what the study found, and that
let it be resumed elsewhere, are small: the journal, the report and each trial's summaries. The sweep copies
them to ``<archive>/<study>/`` after every finished trial, so a long study is kept trial by trial.

Policies, checkpoints, episode logs and videos are never copied: they are large and can be made again.
"""

from __future__ import annotations

import os
from pathlib import Path

from acot.sweep.study import JOURNAL

# Relative to the study directory, glob patterns of what is kept.
RECORDS = (
    "report/summary.md",
    "report/best.yaml",
    "report/pooled.json",
    "sweep.log",
    "trial_*/trial.json",
    "trial_*/eval.json",
    "trial_*/run/metrics.json",
    "trial_*/run/config.yaml",
)


def export(study_dir: Path, dest: Path) -> list[Path]:
    """Copy the study's records (and its journal, when it has one) to ``dest``; -> the files written.

    Unchanged files are left alone; a file the study no longer has is kept (an archive only grows). Each copy
    is written next to its target and renamed over it, so an interrupted export leaves every file whole.
    """
    study_dir, dest = Path(study_dir), Path(dest)
    check_dest(study_dir, dest)
    for stale in dest.rglob(".*.tmp[0-9]*"):  # left by an export that was killed between write and rename
        stale.unlink()
    written = []
    journal = study_dir / JOURNAL
    if journal.is_file() and _write(dest / JOURNAL, _whole_lines(journal.read_bytes())):
        written.append(dest / JOURNAL)
    for pattern in RECORDS:
        for src in sorted(study_dir.glob(pattern)):
            target = dest / src.relative_to(study_dir)
            if src.is_file() and _write(target, src.read_bytes()):
                written.append(target)
    return written


def check_dest(study_dir: Path, dest: Path) -> None:
    """Fails at the sweep's start, not after its first trial: a place inside the study, or not writable."""
    study, target = Path(study_dir).resolve(), Path(dest).resolve()
    if target == study or study in target.parents:
        raise ValueError(
            f"sweep.archive: {dest} is inside the study directory {study_dir}; give another place"
        )
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(
            f"sweep.archive: cannot create {dest} ({e.strerror}); give a writable directory"
        ) from e
    if not os.access(target, os.W_OK):
        raise ValueError(f"sweep.archive: {dest} is not writable; give a writable directory")


def _whole_lines(data: bytes) -> bytes:
    """The journal up to its last complete line: a trial process may be appending to it during the copy,
    and a resumed study must not read half a record."""
    end = data.rfind(b"\n")
    return data[: end + 1] if end >= 0 else b""


def _write(target: Path, data: bytes) -> bool:
    if target.is_file() and target.read_bytes() == data:
        return False
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, target)
    return True

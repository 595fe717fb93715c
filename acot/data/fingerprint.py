"""A LeRobot dataset's content digest, for the checks that must notice a changed dataset: training's resume
check (acot/train/resume.py) and `acot check` (pipelines/check.py), whose verdict stands in for an external
dataset as a DVC dependency. Standard library only: `acot check` runs on every `dvc repro`, so it must start
fast."""

from __future__ import annotations

import hashlib
from pathlib import Path


def fingerprint(root: Path) -> str:
    """A short digest of a dataset's content as far as cheaply known: the bytes of every file of meta/ (info,
    stats, episodes, tasks) and the relative path and size of every file of data/ and videos/. The same dataset
    checked out elsewhere (a DVC experiment's copy) has the same one; a data file rewritten in place at the same
    size does not change it."""
    root = Path(root)
    digest = hashlib.sha256()
    files = [p for part in ("meta", "data", "videos") for p in (root / part).rglob("*") if p.is_file()]
    for path in sorted(files, key=lambda p: p.relative_to(root).as_posix()):
        rel = path.relative_to(root).as_posix()
        digest.update(f"{rel}:{path.stat().st_size}\n".encode())
        if rel.startswith("meta/"):
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]

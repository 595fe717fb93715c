"""Atomic JSON files: written to a temporary sibling and renamed into place.

A crash mid-write never leaves a truncated metrics file for DVC to cache, a half-written statistics file for
training to read, a cache manifest that vouches for a cache that is not there, or an MLflow run record that
a resumed training cannot parse.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_json(path: str | Path, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)

"""A minimal orbax-layout writer for tests: arrays as zarr (v2) in an OCDBT store, or in per-leaf directories
(older orbax), and the `_METADATA` that names them, as orbax's PyTreeCheckpointHandler writes them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_orbax(path: Path, leaves: dict[tuple[str, ...], np.ndarray], ocdbt: bool = True, wrap: tuple = ("params",),
                suffix: tuple = ()) -> Path:  # fmt: skip
    """leaves: key path -> array (ml_dtypes' bfloat16 included); stored under `wrap + key + suffix`. Into an
    existing checkpoint, the leaves are added to it."""
    import tensorstore as ts

    path.mkdir(parents=True, exist_ok=True)
    existing = json.loads((path / "_METADATA").read_text()) if (path / "_METADATA").is_file() else {}
    tree = dict(existing.get("tree_metadata", {}))
    for key, array in leaves.items():
        stored = (*wrap, *key, *suffix)
        name = ".".join(stored)
        if ocdbt:
            kvstore = {"driver": "ocdbt", "base": f"file://{path.resolve()}", "path": name}
        else:
            kvstore = {"driver": "file", "path": str(path.resolve() / name)}
        dtype = ts.bfloat16 if array.dtype.name == "bfloat16" else ts.dtype(array.dtype.name)
        store = ts.open({"driver": "zarr", "kvstore": kvstore}, create=True, dtype=dtype, shape=array.shape).result()
        store.write(array).result()
        tree[str(stored)] = {"key_metadata": [{"key": k, "key_type": 2} for k in stored],
                             "value_metadata": {"value_type": "np.ndarray", "skip_deserialize": False}}  # fmt: skip
    (path / "_METADATA").write_text(json.dumps({"tree_metadata": tree, "use_zarr3": False}))
    return path

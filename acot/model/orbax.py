"""Read an orbax `params/` checkpoint as openpi and ACoT-VLA write them, tensor by tensor, without jax.

openpi saves `{"params": <the model's pure dict>}` with orbax's PyTreeCheckpointHandler: a `_METADATA` JSON
naming every leaf's key path, and one zarr array per leaf, stored in an OCDBT key-value store (`manifest.ocdbt`,
orbax >= 0.5) or in per-leaf directories (older checkpoints). tensorstore, the library orbax itself writes
with, opens each array lazily, so a leaf or one layer of a stacked leaf is read at a time: a Gemma-2B
checkpoint converts in the memory of its largest layer slice, not of the whole tree.

Key paths are tuples of strings without the leading "params" and without the trailing "value" that
`nnx.State`-based train checkpoints add ("PaliGemma", "llm", "layers", "attn", "q_einsum", "w").
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import torch

Key = tuple[str, ...]


def is_orbax_checkpoint(path: str | Path) -> bool:
    """A `params/` directory (or a step directory holding one) that orbax wrote."""
    path = Path(path).expanduser()
    return (path / "_METADATA").is_file() or (path / "params" / "_METADATA").is_file()


class OrbaxParams:
    """The leaves of one orbax params checkpoint. `path`: the `params/` directory, or a step directory that
    holds one (openpi's `<checkpoint>/<step>/params`)."""

    def __init__(self, path: str | Path):
        path = Path(path).expanduser()
        if (path / "params" / "_METADATA").is_file():
            path = path / "params"
        if not (path / "_METADATA").is_file():
            raise FileNotFoundError(
                f"{path} is not an orbax params checkpoint (no _METADATA): give the `params/` directory of an "
                "openpi / ACoT-VLA checkpoint, e.g. <checkpoint_dir>/<step>/params."
            )
        self.path = path.resolve()
        meta = json.loads((path / "_METADATA").read_text())
        self._driver = "zarr3" if meta.get("use_zarr3") else "zarr"
        self._ocdbt = (path / "manifest.ocdbt").is_file()
        names: dict[Key, str] = {}
        for raw in meta.get("tree_metadata", {}):
            stored = tuple(str(k) for k in ast.literal_eval(raw))
            names[_strip(stored)] = ".".join(stored)
        if not names:
            raise ValueError(f"{path}/_METADATA lists no arrays: not a params checkpoint.")
        self._names = names
        self._open: dict[Key, object] = {}

    def keys(self) -> list[Key]:
        return sorted(self._names)

    def __iter__(self):
        return iter(self.keys())

    def __contains__(self, key: Key) -> bool:
        return key in self._names

    def _array(self, key: Key):
        if key not in self._names:
            raise KeyError(f"{'/'.join(key)} is not in the checkpoint {self.path}")
        if key not in self._open:
            import tensorstore as ts

            name = self._names[key]
            if self._ocdbt:
                kvstore = {"driver": "ocdbt", "base": f"file://{self.path}", "path": name}
            else:
                kvstore = {"driver": "file", "path": str(self.path / name)}
            self._open[key] = ts.open({"driver": self._driver, "kvstore": kvstore}, open=True).result()
        return self._open[key]

    def shape(self, key: Key) -> tuple[int, ...]:
        return tuple(int(n) for n in self._array(key).shape)

    def dtype(self, key: Key) -> str:
        return str(self._array(key).dtype.name)

    def read(self, key: Key, index: int | None = None) -> torch.Tensor:
        """The leaf (or its slice `index` along the first axis, e.g. one layer of a scanned stack) as a CPU
        tensor in the stored dtype (bfloat16 stays bfloat16)."""
        array = self._array(key)
        if index is not None:
            array = array[index]
        return to_torch(array.read().result())


def _strip(key: Key) -> Key:
    if key and key[0] == "params":
        key = key[1:]
    if key and key[-1] == "value":  # nnx.State leaves of train checkpoints
        key = key[:-1]
    return key


def to_torch(array: np.ndarray) -> torch.Tensor:
    """numpy (ml_dtypes' bfloat16 included) -> torch, without a float32 detour for bfloat16."""
    array = np.ascontiguousarray(array)
    if array.dtype.name == "bfloat16":
        return torch.from_numpy(array.view(np.uint16)).view(torch.bfloat16)
    return torch.from_numpy(array)

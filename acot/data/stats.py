"""Exact normalisation statistics, streamed over every frame of a LeRobot dataset.

The official recipe estimates statistics from a small sample of frames; ours are exact and still use memory
independent of the dataset's size:

- mean / std / min / max: one streaming pass with Chan et al.'s parallel update (numerically stable merging of
  per-episode moments), in float64.
- q01 / q99: exact order statistics by histogram refinement. Each pass streams the data again and histograms
  only the values inside the current bracket of the wanted rank; the bracket shrinks by ~``bins`` per pass until
  it holds at most ``max_exact`` values, which are then collected and selected exactly; each pass shrinks the
  bracket, so it terminates, and in practice one to three passes suffice. Quantiles follow numpy's
  default ('linear') definition, so they equal ``np.quantile`` on the full arrays.

Statistics are computed for ``state`` (observation.state), ``env_state`` (observation.environment_state, when
the dataset has it), ``actions`` (per-frame action) and ``coarse_actions``: the values of the coarse chunks exactly as the model sees them (every frame t contributes
a[t : t + (H_ref-1)*s + 1 : s] minus padded steps), so frames near episode ends weigh as they do in training.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from tqdm import tqdm

from acot.data.chunks import episode_chunks
from acot.data.lerobot_files import data_files
from acot.data.spec import ACTION, ENV_STATE, STATE, ChunkSpec
from acot.jsonio import write_json

QUANTILES = (0.01, 0.99)
STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99", "count")

# A source yields, per episode, the named [n, d] float arrays to take statistics of; it can be iterated again.
Source = Callable[[], Iterator[dict[str, np.ndarray]]]


@dataclass
class _Moments:
    """Running count, mean and sum of squared deviations (M2), per dimension, in float64."""

    dim: int
    count: int = 0
    mean: np.ndarray = field(init=False)
    m2: np.ndarray = field(init=False)
    min: np.ndarray = field(init=False)
    max: np.ndarray = field(init=False)

    def __post_init__(self):
        self.mean = np.zeros(self.dim)
        self.m2 = np.zeros(self.dim)
        self.min = np.full(self.dim, np.inf)
        self.max = np.full(self.dim, -np.inf)

    def update(self, x: np.ndarray) -> None:  # x: [n, d]
        n = len(x)
        if n == 0:
            return
        x = x.astype(np.float64)
        b_mean = x.mean(axis=0)
        b_m2 = ((x - b_mean) ** 2).sum(axis=0)
        total = self.count + n
        delta = b_mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + b_m2 + delta**2 * (self.count * n / total)
        self.count = total
        self.min = np.minimum(self.min, x.min(axis=0))
        self.max = np.maximum(self.max, x.max(axis=0))

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.count, 1))


def _order_statistics(
    source: Source, key: str, ranks: np.ndarray, lo: np.ndarray, hi: np.ndarray, bins: int, max_exact: int
) -> np.ndarray:
    """Exact values of the given 0-based ``ranks`` for every dimension of ``key``: returns [len(ranks), d].

    Per (rank, dim) the answer lies in the inclusive bracket [lo, hi]; ``below`` counts the values under it.
    The next bracket is the [min, max] of the values that fell in the histogram bin holding the rank. Bin
    assignment is monotone in the value (IEEE arithmetic is), so that bracket holds exactly that bin's values
    and the counts stay exact; its min and max land in the first and last bin, so each pass shrinks it.
    """
    n_ranks, dim = len(ranks), len(lo)
    lo = np.broadcast_to(lo, (n_ranks, dim)).astype(np.float64).copy()
    hi = np.broadcast_to(hi, (n_ranks, dim)).astype(np.float64).copy()
    below = np.zeros((n_ranks, dim), dtype=np.int64)
    result = np.full((n_ranks, dim), np.nan)
    todo = lo < hi
    result[~todo] = lo[~todo]  # a constant dimension
    while todo.any():
        pairs = list(zip(*np.nonzero(todo)))
        count = {p: 0 for p in pairs}
        hist = {p: np.zeros(bins, dtype=np.int64) for p in pairs}
        bin_min = {p: np.full(bins, np.inf) for p in pairs}
        bin_max = {p: np.full(bins, -np.inf) for p in pairs}
        kept: dict[tuple, list[np.ndarray] | None] = {p: [] for p in pairs}
        for episode in source():
            x = episode[key].astype(np.float64)  # [n, d]
            for r, d in pairs:
                col = x[:, d]
                inside = col[(col >= lo[r, d]) & (col <= hi[r, d])]
                count[r, d] += len(inside)
                pos = np.minimum(
                    ((inside - lo[r, d]) / (hi[r, d] - lo[r, d]) * bins).astype(np.int64), bins - 1
                )
                hist[r, d] += np.bincount(pos, minlength=bins)
                np.minimum.at(bin_min[r, d], pos, inside)
                np.maximum.at(bin_max[r, d], pos, inside)
                if kept[r, d] is not None:
                    kept[r, d].append(inside)
                    if count[r, d] > max_exact:
                        kept[r, d] = None  # too many to hold: narrow the bracket with the histogram instead
        for r, d in pairs:
            k = ranks[r] - below[r, d]  # rank inside the bracket
            assert 0 <= k < count[r, d], "rank fell outside its bracket"
            if kept[r, d] is not None:
                result[r, d] = np.partition(np.concatenate(kept[r, d]), k)[k]
                todo[r, d] = False
                continue
            cum = np.cumsum(hist[r, d])
            b = int(np.searchsorted(cum, k, side="right"))  # first bin whose cumulative count exceeds k
            below[r, d] += cum[b - 1] if b > 0 else 0
            lo[r, d], hi[r, d] = bin_min[r, d][b], bin_max[r, d][b]
            if lo[r, d] == hi[r, d]:
                result[r, d] = lo[r, d]
                todo[r, d] = False
    return result


def compute_stats(
    source: Source, *, bins: int = 4096, max_exact: int = 1 << 16, progress: bool = False
) -> dict[str, dict[str, list[float]]]:
    """Exact mean/std/min/max/q01/q99 per dimension of every array the source yields."""
    moments: dict[str, _Moments] = {}
    for episode in tqdm(source(), desc="stats: moments", disable=not progress, unit="ep"):
        for key, x in episode.items():
            if x.ndim != 2:
                raise ValueError(f"stats source must yield [n, d] arrays; {key!r} has shape {x.shape}")
            if not np.isfinite(x).all():
                raise ValueError(f"{key!r} contains NaN or Inf; run `acot validate` to find the frame")
            moments.setdefault(key, _Moments(x.shape[1])).update(x)
    if not moments:
        raise ValueError("the dataset yielded no frames; nothing to compute statistics of")
    stats = {}
    for key, m in moments.items():
        # numpy 'linear' quantile: interpolate between order statistics floor((n-1)p) and ceil((n-1)p).
        positions = np.array([(m.count - 1) * q for q in QUANTILES])
        ranks = np.unique(np.concatenate([np.floor(positions), np.ceil(positions)]).astype(np.int64))
        values = _order_statistics(source, key, ranks, m.min, m.max, bins, max_exact)
        by_rank = dict(zip(ranks.tolist(), values))
        entry = {"mean": m.mean, "std": m.std, "min": m.min, "max": m.max}
        for q, pos in zip(QUANTILES, positions):
            f, c = math.floor(pos), math.ceil(pos)
            a, b, t = by_rank[f], by_rank[c], pos - f
            # numpy's lerp, bit for bit: from the nearer end, so the result is monotone and exact at t = 1
            entry[f"q{round(q * 100):02d}"] = b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t
        stats[key] = {name: np.asarray(v, dtype=np.float64).tolist() for name, v in entry.items()}
        stats[key]["count"] = m.count
    return stats


def lerobot_episode_source(root: Path, chunk: ChunkSpec, *, state: bool = True) -> Source:
    """Stream a LeRobot v3 dataset's tabular data episode by episode (only state/action columns are read, and
    observation.environment_state where the dataset has it)."""
    files = data_files(root)
    columns = ["episode_index", ACTION] + ([STATE] if state else [])
    schema = pq.read_schema(files[0])
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise ValueError(f"{files[0]} lacks column(s) {missing}; found {schema.names}")
    if ENV_STATE in schema.names:
        columns.append(ENV_STATE)
    vectors = {STATE: "state", ENV_STATE: "env_state"}
    vectors = {c: name for c, name in vectors.items() if c in columns}

    def episodes() -> Iterator[dict[str, np.ndarray]]:
        current, rows = None, []
        for path in files:
            for batch in pq.ParquetFile(path).iter_batches(columns=columns, batch_size=8192):
                table = batch.to_pydict()
                for i, ep in enumerate(table["episode_index"]):
                    if ep != current and rows:
                        yield _episode_arrays(rows, chunk, vectors)
                        rows = []
                    current = ep
                    rows.append({c: table[c][i] for c in (ACTION, *vectors)})
        if rows:
            yield _episode_arrays(rows, chunk, vectors)

    return episodes


def _episode_arrays(rows: list[dict], chunk: ChunkSpec, vectors: dict[str, str]) -> dict[str, np.ndarray]:
    actions = np.asarray([r[ACTION] for r in rows], dtype=np.float32)  # [T, a]
    chunks = episode_chunks(actions, chunk)
    coarse = chunks["coarse_actions"][~chunks["coarse_is_pad"]]  # [n_valid, a]
    out = {"actions": actions, "coarse_actions": coarse}
    for column, name in vectors.items():
        out[name] = np.asarray([r[column] for r in rows], dtype=np.float32)
    return out


def save_stats(stats: dict, path: Path, **meta) -> None:
    write_json(path, {**stats, "meta": meta})


def load_stats(path: Path) -> dict[str, dict[str, np.ndarray]]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"normalisation statistics not found at {path}; create them with `acot stats`")
    raw = json.loads(path.read_text())
    return {
        key: {name: np.asarray(v, dtype=np.float32) for name, v in entry.items() if name != "count"}
        for key, entry in raw.items()
        if key != "meta"
    }

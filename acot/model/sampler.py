"""A compiled denoising loop: the per-step suffix pass of `ACoTPolicy.sample_actions`, compiled once per shape.

A chunk is one prefix pass, then `ear_steps` EAR and `action_steps` action Euler steps: 20 small suffix passes
over a fixed KV cache. At batch 1 their cost is per-op dispatch, not FLOPs, so the step is the unit to compile:
`ACoTPolicy.stream_velocity(stream, x, t, keys, values, mask, positions, guides)` keeps every input's shape
from step to step (the masks and positions are built once per chunk, t is a [b] tensor, not a Python float),
so one graph per (stream, batch shape) serves every step of every chunk.

Modes (`serve.inference.compile`, read by `acot serve`, `acot rollout`, `acot openloop` and the benchmarks):
- `none`: eager.
- `default`: `torch.compile(fullgraph=True, dynamic=False)`; inductor on CPU (C++ / OpenMP kernels) and GPU.
- `graphs`: CUDA only, inductor with CUDA graphs (`mode="reduce-overhead"`): each step replays one captured
  graph, its inputs copied into static buffers, no kernel launches from Python and no host synchronisation.

The first call of a shape compiles (tens of seconds on CPU); `PolicyRunner.warmup` does it at load.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

COMPILE_MODES = ("none", "default", "graphs")


def compiled_velocity(fn: Callable, mode: str) -> Callable | None:
    """`fn` compiled for `mode`; None for `none` (the policy then calls its eager method)."""
    if mode not in COMPILE_MODES:
        raise ValueError(f"compile={mode!r} is not one of {COMPILE_MODES}")
    if mode == "none":
        return None
    # dynamo keeps one cache per code object: every policy in a process shares `stream_velocity`'s, one graph per
    # (policy, stream, batch shape). The default limit of 8 fits one policy; a benchmark timing several in one
    # process (benchmarks/chunk_compile.py, chunk_latency.py) needs more.
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    if mode == "graphs":
        if not torch.cuda.is_available():
            raise ValueError("compile=graphs captures CUDA graphs and needs a CUDA device; use compile=default on CPU")
        return torch.compile(fn, fullgraph=True, dynamic=False, mode="reduce-overhead")
    return torch.compile(fn, fullgraph=True, dynamic=False)


def graph_count() -> int:
    """Graphs dynamo has compiled in this process so far (a recompilation adds one)."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])

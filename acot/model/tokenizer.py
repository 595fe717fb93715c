"""Prompt tokenizers and the pi0 / pi0.5 prompt formats.

Three tokenizers behind one small protocol: PaliGemma's SentencePiece model from a local file (full model)
and two no-download ones for models trained from scratch: UTF-8 bytes (tiny) and hashed words (small, where
every prompt token is a row through the whole LLM: "pick up the soda can and put it in its bin" is 43 byte
tokens but 12 word tokens).

Prompt format (openpi): without state `<bos> encode(task) encode("\\n")`, the newline encoded on its own as
openpi's PaligemmaTokenizer does (SentencePiece may merge a trailing newline into the last piece otherwise);
with discrete state (pi0.5) the normalised state is cut into 256 bins over [-1, 1] and written into the text:
`<bos> encode("Task: {task}, State: 12 200 ...;\\nAction: ")`.
"""

from __future__ import annotations

import re
import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from acot.model.config import BYTE_VOCAB_SIZE, TokenizerConfig

STATE_BINS = 256


class PromptTokenizer(Protocol):
    vocab_size: int
    bos_id: int

    def encode(self, text: str) -> list[int]: ...


class ByteTokenizer:
    """ids: 0 pad, 1 bos, 2 eos, 3 + byte value."""

    vocab_size = BYTE_VOCAB_SIZE
    pad_id, bos_id, eos_id = 0, 1, 2
    _offset = 3

    def encode(self, text: str) -> list[int]:
        return [b + self._offset for b in text.encode("utf-8")]

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(i - self._offset for i in ids if i >= self._offset).decode("utf-8", errors="replace")


class WordHashTokenizer:
    """ids: 0 pad, 1 bos, 2 eos, 3 + crc32(piece) mod (vocab_size - 3) for each lower-cased word or punctuation
    mark. Stateless (no vocabulary file travels with a checkpoint) and stable across processes and Python
    versions (crc32, not ``hash``). Two distinct words share an id with probability ~1/4096 per pair, harmless
    for instruction sets of a few hundred words; `collisions` lists them for a given set of prompts."""

    pad_id, bos_id, eos_id = 0, 1, 2
    _offset = 3
    _pieces = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")

    def __init__(self, vocab_size: int):
        if vocab_size <= self._offset:
            raise ValueError(f"the word tokenizer needs vocab_size > {self._offset}, got {vocab_size}")
        self.vocab_size = vocab_size
        self._buckets = vocab_size - self._offset

    def pieces(self, text: str) -> list[str]:
        return self._pieces.findall(text.lower())

    def encode(self, text: str) -> list[int]:
        return [self._offset + zlib.crc32(p.encode("utf-8")) % self._buckets for p in self.pieces(text)]

    def collisions(self, texts: Sequence[str]) -> dict[int, list[str]]:
        """Ids that more than one distinct piece of ``texts`` maps to."""
        owners: dict[int, set[str]] = {}
        for text in texts:
            for piece, i in zip(self.pieces(text), self.encode(text), strict=True):
                owners.setdefault(i, set()).add(piece)
        return {i: sorted(p) for i, p in owners.items() if len(p) > 1}


class SentencePieceTokenizer:
    def __init__(self, path: str | Path):
        import sentencepiece

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"SentencePiece model not found at {str(path)!r}. The full model needs PaliGemma's tokenizer: "
                "set model.tokenizer.path to a local copy of `paligemma_tokenizer.model` (big_vision / openpi "
                "assets), or use model.tokenizer.kind=bytes for models trained from scratch."
            )
        self._sp = sentencepiece.SentencePieceProcessor(model_file=str(path))
        self.vocab_size = int(self._sp.get_piece_size())
        self.bos_id = int(self._sp.bos_id())
        if self.bos_id < 0:
            raise ValueError(f"SentencePiece model {str(path)!r} defines no BOS piece; PaliGemma's does.")

    def encode(self, text: str) -> list[int]:
        return list(self._sp.encode(text))

    def decode(self, ids: Sequence[int]) -> str:
        return self._sp.decode(list(ids))


def build_tokenizer(cfg: TokenizerConfig) -> PromptTokenizer:
    if cfg.kind == "bytes":
        tokenizer: PromptTokenizer = ByteTokenizer()
    elif cfg.kind == "words":
        tokenizer = WordHashTokenizer(cfg.vocab_size)
    else:
        if cfg.path is None:
            raise ValueError(
                "model.tokenizer.kind=sentencepiece needs model.tokenizer.path: the local path of PaliGemma's "
                "SentencePiece `tokenizer.model` (nothing is downloaded)."
            )
        tokenizer = SentencePieceTokenizer(cfg.path)
    if tokenizer.vocab_size > cfg.vocab_size:
        raise ValueError(
            f"the tokenizer has {tokenizer.vocab_size} ids but the LLM embedding has model.tokenizer.vocab_size="
            f"{cfg.vocab_size} rows; raise vocab_size to at least {tokenizer.vocab_size}."
        )
    return tokenizer


def discretize_state(state: np.ndarray) -> np.ndarray:
    """Normalised state [..., s] -> bin ids in [0, 255] (values outside [-1, 1] fall in the edge bins)."""
    edges = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    return np.clip(np.digitize(state, edges) - 1, 0, STATE_BINS - 1)


def format_prompt(task: str, state_bins: Sequence[int] | None) -> tuple[str, ...]:
    """The prompt's text segments, each encoded on its own (after <bos>)."""
    cleaned = task.strip().replace("_", " ").replace("\n", " ")
    if state_bins is None:
        return cleaned, "\n"
    return (f"Task: {cleaned}, State: {' '.join(str(int(v)) for v in state_bins)};\nAction: ",)


def tokenize_prompts(
    tokenizer: PromptTokenizer,
    tasks: Sequence[str],
    max_len: int,
    states: np.ndarray | Tensor | None = None,  # [b, s] normalised, only for the discrete-state prompt
) -> tuple[Tensor, Tensor]:
    """-> tokens [b, max_len] long (right-padded with 0), mask [b, max_len] bool."""
    bins = None
    if states is not None:
        states_np = (
            states.detach().cpu().float().numpy() if isinstance(states, Tensor) else np.asarray(states)
        )
        bins = discretize_state(states_np)
    tokens = np.zeros((len(tasks), max_len), dtype=np.int64)
    mask = np.zeros((len(tasks), max_len), dtype=bool)
    for i, task in enumerate(tasks):
        segments = format_prompt(task, None if bins is None else bins[i])
        ids = [tokenizer.bos_id, *(t for segment in segments for t in tokenizer.encode(segment))]
        if len(ids) > max_len:
            warnings.warn(
                f"prompt of {len(ids)} tokens truncated to max_token_len={max_len}: {task[:60]!r} (raise "
                "model.max_token_len, or use model.tokenizer.kind=words for shorter prompts)",
                stacklevel=2,
            )
            ids = ids[:max_len]
        tokens[i, : len(ids)] = ids
        mask[i, : len(ids)] = True
    return torch.from_numpy(tokens), torch.from_numpy(mask)

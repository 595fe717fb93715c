"""Tokenizers, prompt formats and the Observation boundary."""

from __future__ import annotations

import io

import numpy as np
import pytest
import sentencepiece
import torch

from acot.model.config import WORD_VOCAB_SIZE, TokenizerConfig
from acot.model.observation import Observation
from acot.model.tokenizer import (
    ByteTokenizer,
    SentencePieceTokenizer,
    WordHashTokenizer,
    build_tokenizer,
    discretize_state,
    format_prompt,
    tokenize_prompts,
)
from tests.model.helpers import tiny_config


def test_prompt_formats():
    # the text segments, each encoded on its own after <bos>: openpi encodes the newline separately
    assert format_prompt(" pick_up the\ncube ", None) == ("pick up the cube", "\n")
    assert format_prompt("lift", [0, 255]) == ("Task: lift, State: 0 255;\nAction: ",)
    assert discretize_state(np.array([-1.0, -0.999, 0.0, 0.999, 1.0, 7.0])).tolist() == [
        0,
        0,
        128,
        255,
        255,
        255,
    ]


def test_byte_tokenizer_pads_and_truncates():
    tok = ByteTokenizer()
    tokens, mask = tokenize_prompts(tok, ["ab", "é"], max_len=4)
    assert tokens.tolist() == [[1, 100, 101, 13], [1, 198, 172, 13]]  # bos, bytes + 3, "\n"
    assert mask.all()
    tokens, mask = tokenize_prompts(tok, ["a"], max_len=5)
    assert tokens.tolist() == [[1, 100, 13, 0, 0]] and mask.tolist() == [[True, True, True, False, False]]
    with pytest.warns(UserWarning, match="truncated"):
        tokenize_prompts(tok, ["a long prompt"], max_len=3)
    assert tok.decode(tok.encode("pick the cube")) == "pick the cube"


def test_word_tokenizer_one_token_per_word():
    tok = build_tokenizer(TokenizerConfig(kind="words", vocab_size=WORD_VOCAB_SIZE))
    assert isinstance(tok, WordHashTokenizer)
    assert tok.pieces("Pick up the soda_can, then\nstop.") == [
        "pick",
        "up",
        "the",
        "soda",
        "_",
        "can",
        ",",
        "then",
        "stop",
        ".",
    ]
    # case and whitespace do not change ids; every id is inside the embedding, past pad/bos/eos
    assert tok.encode("Lift  the RED cube") == tok.encode("lift the red cube")
    ids = tok.encode("pick up the soda can and put it in its bin")
    assert len(ids) == 11 and all(3 <= i < WORD_VOCAB_SIZE for i in ids)
    assert len(set(ids)) == 11  # no two of these words share a bucket
    # stable across processes and Python versions: crc32, not the salted built-in hash
    assert tok.encode("cube") == [3 + 0x30FEB1B8 % 4096]
    tokens, mask = tokenize_prompts(tok, ["lift the red cube"], max_len=8)
    assert tokens[0, :5].tolist() == [tok.bos_id, *tok.encode("lift the red cube")] and int(mask.sum()) == 5


def test_word_tokenizer_collisions_and_config_bounds():
    tok = WordHashTokenizer(3 + 2)  # two buckets: two of three distinct words must share one
    clash = tok.collisions(["red green blue", "red"])
    assert clash == {4: ["green", "red"]}
    assert WordHashTokenizer(WORD_VOCAB_SIZE).collisions(["lift the red cube", "stack the red cube"]) == {}
    with pytest.raises(ValueError, match="too few hash buckets"):
        TokenizerConfig(kind="words", vocab_size=100)


@pytest.fixture(scope="module")
def spm_model(tmp_path_factory) -> str:
    """A tiny SentencePiece model trained here (the real PaliGemma model is never downloaded)."""
    text = [
        "pick up the red cube",
        "stack the green block on the red cube",
        "Task: open, State: 1 2;\nAction: ",
    ]
    text += [" ".join(str(i) for i in range(j, j + 8)) for j in range(0, 256, 8)]
    buffer = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(text * 20),
        model_writer=buffer,
        vocab_size=60,
        model_type="unigram",
        minloglevel=2,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
    )
    path = tmp_path_factory.mktemp("spm") / "tokenizer.model"
    path.write_bytes(buffer.getvalue())
    return str(path)


def test_sentencepiece_path(spm_model):
    tok = build_tokenizer(TokenizerConfig(kind="sentencepiece", path=spm_model, vocab_size=60))
    assert isinstance(tok, SentencePieceTokenizer) and tok.vocab_size == 60
    ids = tok.encode("pick up the red cube")
    assert tok.decode(ids) == "pick up the red cube"
    tokens, mask = tokenize_prompts(
        tok, ["stack the green block"], max_len=128, states=np.array([[0.0, -1.0]])
    )
    n = int(mask.sum())
    assert tokens[0, 0] == tok.bos_id
    assert tok.decode(tokens[0, 1:n].tolist()) == "Task: stack the green block, State: 128 0;\nAction: "
    with pytest.raises(ValueError, match="raise vocab_size to at least 60"):
        build_tokenizer(TokenizerConfig(kind="sentencepiece", path=spm_model, vocab_size=50))


def test_missing_tokenizer_path_says_what_to_provide(tmp_path):
    with pytest.raises(FileNotFoundError, match="paligemma_tokenizer.model"):
        build_tokenizer(TokenizerConfig(kind="sentencepiece", path=str(tmp_path / "nope.model")))
    with pytest.raises(ValueError, match="needs model.tokenizer.path"):
        build_tokenizer(TokenizerConfig(kind="sentencepiece", path=None))


def test_observation_from_batch():
    cfg = tiny_config("baseline", state_mode="discrete", max_token_len=64)
    front, wrist = cfg.image_keys
    batch = {
        front: torch.full(
            (2, 3, 48, 64), 255, dtype=torch.uint8
        ),  # other size and aspect: resized with padding
        "task": ["lift", "stack"],
        "observation.state": torch.zeros(2, 3),  # fewer dims than state_dim: zero-padded
    }
    obs = Observation.from_batch(batch, cfg, ByteTokenizer())
    assert obs.images[front].shape == (2, 3, 32, 32) and obs.images[front].max() == 1.0
    assert obs.images[front].min() == -1.0  # the padding band
    assert obs.image_masks[front].all() and not obs.image_masks[wrist].any()  # absent camera is masked
    assert obs.state.shape == (2, cfg.state_dim)
    text = ByteTokenizer().decode(obs.tokenized_prompt[0][obs.tokenized_prompt_mask[0]].tolist())
    assert text == "Task: lift, State: 128 128 128 128 128;\nAction: "
    with pytest.raises(ValueError, match="none of the model's cameras"):
        Observation.from_batch({"task": ["x"]}, cfg, ByteTokenizer())
    with pytest.raises(ValueError, match="needs 'observation.state'"):
        Observation.from_batch({front: batch[front], "task": ["a", "b"]}, cfg, ByteTokenizer())

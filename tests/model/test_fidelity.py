"""Where the official model is the reference: glue initialisation and the prompt's tokenisation."""

from __future__ import annotations

import torch
from torch import nn

from acot.model.policy import ACoTPolicy
from acot.model.presets import tiny
from acot.model.tokenizer import tokenize_prompts


def test_glue_is_normal_002_with_zero_biases():
    torch.manual_seed(0)
    policy = ACoTPolicy(tiny())
    glue = [policy.guidance, policy.iar]
    linears = [m for g in glue for m in g.modules() if isinstance(m, nn.Linear)]
    weights = torch.cat([m.weight.flatten() for m in linears])
    assert abs(weights.std().item() - 0.02) < 0.001 and abs(weights.mean().item()) < 0.001
    assert all(m.bias is None or not m.bias.any() for m in linears)
    grouped = [p for n, p in policy.iar.named_parameters() if n.endswith("weight")]  # GroupedLinear, queries
    assert grouped and all(abs(p.std().item() - 0.02) < 0.003 for p in grouped)


class _Recorder:
    """A tokenizer that records each call to encode (one id per character, like bytes)."""

    bos_id = 1

    def __init__(self):
        self.calls: list[str] = []

    def encode(self, text: str) -> list[int]:
        self.calls.append(text)
        return [3 + ord(c) % 200 for c in text]


def test_prompt_is_encoded_as_openpi_does():
    """openpi: encode(cleaned task, add_bos) + encode("\\n") without state; one encode of the full
    "Task: ..., State: ...;\\nAction: " with the discrete state."""
    tok = _Recorder()
    tokens, mask = tokenize_prompts(tok, [" pick_up the\ncube "], max_len=32)
    assert tok.calls == ["pick up the cube", "\n"]
    assert tokens[0, : int(mask.sum())].tolist() == [1, *tok.encode("pick up the cube"), *tok.encode("\n")]
    tok.calls.clear()
    tokenize_prompts(tok, ["lift"], max_len=64, states=torch.tensor([[-1.0, 1.0]]))
    assert tok.calls == ["Task: lift, State: 0 255;\nAction: "]

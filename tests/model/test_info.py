"""Parameter reports: `full` builds on the meta device and matches the official per-component counts."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest

from acot.model.info import model_info
from acot.model.presets import full, small, tiny


def _millions(n: int) -> float:
    return round(n / 1e6, 1)


def test_full_matches_the_official_parameter_counts():
    start = time.perf_counter()
    info = model_info(full())
    assert time.perf_counter() - start < 60  # seconds in practice; generous for a loaded CI machine
    json.dumps(info)
    c = {name: _millions(v["params"]) for name, v in info["components"].items()}
    assert c == {
        "vision": 414.8,  # SigLIP So400m/14 at 224 + projector to 2048
        "embedder": 526.6,
        "llm": 1981.9,
        "ear_expert": 427.9,  # Gemma-300M shape incl. adaRMS
        "action_expert": 427.9,
        "glue": 33.9,  # IAR + AGP (~34M)
        "projections": 4.3,  # in/out projections + time MLPs of both flows
    }
    assert round(info["total_params"] / 1e9, 2) == 3.82
    assert round(info["trainable_params"] / 1e9, 2) == 1.31  # LLM and embedder frozen
    assert info["tokens"] == {"prefix": 2 * 256 + 200, "ear": 15, "action": 10}


def test_variants_and_freezing_change_the_report():
    base = model_info(dataclasses.replace(tiny(), variant="baseline"))
    assert "ear_expert" not in base["components"]
    assert base["components"]["glue"]["params"] == 0
    ear = model_info(dataclasses.replace(tiny(), variant="ear"))
    assert ear["components"]["ear_expert"]["params"] > 0 and ear["total_params"] > base["total_params"]
    unfrozen = model_info(dataclasses.replace(full(), freeze=dataclasses.replace(full().freeze, llm=False)))
    assert unfrozen["components"]["llm"]["trainable"] < unfrozen["components"]["llm"]["params"]  # dead tail


@pytest.mark.parametrize(("preset", "low", "high"), [(tiny, 1e6, 5e6), (small, 2e6, 15e6)])
def test_preset_sizes(preset, low, high):
    assert low <= model_info(preset())["total_params"] <= high

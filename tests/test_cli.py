"""The `acot` console script: help, dispatch, error messages, and that every config composes into typed specs."""

import subprocess
import sys
from pathlib import Path

import pytest

from pipelines.cli import COMMANDS, compose, main
from pipelines.common import dataset_spec

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_command_help_shows_composed_config(capsys):
    assert main(["stats", "--help", "benchmark=sim_lift"]) == 0
    out = capsys.readouterr().out
    assert "Exact normalisation statistics" in out and "name: sim_lift" in out


def test_unknown_command_suggests(capsys):
    assert main(["statz"]) == 2
    assert "Did you mean 'stats'" in capsys.readouterr().err


def test_missing_required_path_is_a_clear_error(capsys):
    assert main(["stats", "benchmark=sim_lift"]) == 2
    assert "missing `dataset=`" in capsys.readouterr().err


def test_bad_override_is_a_config_error(capsys):
    assert main(["stats", "benchmark=nope"]) == 2
    assert "config error" in capsys.readouterr().err


@pytest.mark.parametrize("benchmark", sorted(p.stem for p in (CONFIGS / "benchmark").glob("*.yaml")))
def test_every_benchmark_composes_into_a_spec(benchmark):
    spec = dataset_spec(compose([f"benchmark={benchmark}"]))
    assert spec.name == benchmark
    assert spec.min_episode_length == spec.chunk.action_horizon


def test_unknown_spec_key_names_the_path():
    with pytest.raises(ValueError, match=r"'fpz' in benchmark.spec.*Did you mean 'fps'"):
        dataset_spec(compose(["+benchmark.spec.fpz=3"]))


def test_console_script_runs():
    exe = Path(sys.executable).parent / "acot"
    proc = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "usage: acot" in proc.stdout


@pytest.mark.parametrize("benchmark", sorted(p.stem for p in (CONFIGS / "benchmark").glob("*.yaml")))
def test_every_benchmark_has_an_evaluation_suite(benchmark, capsys):
    """Each benchmark's rollout config names a registered suite whose config builds (no simulator needed);
    a real robot's says so, and `acot rollout` points to `acot openloop`."""
    from acot.eval.suites import build_suite
    from pipelines.common import plain
    from pipelines.rollout import REAL_ROBOT

    cfg = compose([f"benchmark={benchmark}"])
    if cfg.rollout.env.kind == REAL_ROBOT:
        assert main(["rollout", f"benchmark={benchmark}", "output=x"]) == 2
        err = capsys.readouterr().err
        assert "real robot" in err and f"acot openloop benchmark={benchmark}" in err
        return
    suite = build_suite(plain(cfg.rollout.env), dataset_spec(cfg))
    assert suite.tasks()


def test_auxiliary_target_width_comes_from_the_benchmark():
    from pipelines.common import model_config

    cfg = compose(["+model.aux.kind=env_state"])
    model = model_config(cfg, dataset_spec(cfg), 9)
    assert (model.aux.kind, model.aux.dim) == ("env_state", 6)  # sim: two object slots of 3
    with pytest.raises(ValueError, match="contradicts benchmark sim"):
        model_config(compose(["+model.aux.kind=env_state", "+model.aux.dim=4"]), dataset_spec(cfg), 9)
    libero = compose(["benchmark=libero", "+model.aux.kind=env_state"])
    with pytest.raises(ValueError, match="model.aux.kind=none"):
        model_config(libero, dataset_spec(libero), None)
    # sim's own model section turns the target (and keypoint tokens) on; the command line still wins over it
    default = model_config(compose([]), dataset_spec(cfg), 9)
    assert (default.aux.kind, default.aux.dim, default.vision.keypoints) == ("env_state_guide", 6, 16)
    assert (default.aux.feed_source, default.aux.feed_noise, default.vision.keypoint_heat) == (
        "truth",
        0.4,
        "standardized",
    )
    # another kind does not inherit sim's env_state_guide settings (which it would reject)
    assert (model.aux.feed_source, model.aux.feed_noise) == ("estimate", 0.0)
    assert (
        model_config(compose(["+model.aux.feed_noise=0.2"]), dataset_spec(cfg), 9).aux.feed_source == "truth"
    )
    assert (default.vision.keypoint_channels, default.vision.keypoint_readout) == (16, "summary")
    tokens = model_config(compose(["+model.vision.keypoint_readout=tokens"]), dataset_spec(cfg), 9)
    assert (tokens.vision.keypoint_readout, tokens.vision.keypoint_feed) == ("tokens", True)
    assert default.vision.keypoint_feed
    assert default.vision.patch_size == 16  # merged into the preset's vision section, not replacing it
    off = model_config(compose(["+model.aux.kind=none", "+model.vision.keypoints=0"]), dataset_spec(cfg), 9)
    assert (off.aux.kind, off.vision.keypoints, off.vision.keypoint_feed) == ("none", 0, False)
    fed_off = model_config(compose(["+model.vision.keypoint_feed=false"]), dataset_spec(cfg), 9)
    assert (fed_off.vision.keypoints, fed_off.vision.keypoint_feed) == (16, False)
    with pytest.raises(ValueError, match="needs keypoints"):  # asked for both: the contradiction is reported
        model_config(
            compose(["+model.vision.keypoints=0", "+model.vision.keypoint_feed=true"]), dataset_spec(cfg), 9
        )
    plain_libero = compose(["benchmark=libero"])
    assert model_config(plain_libero, dataset_spec(plain_libero), None).aux.kind == "none"


def test_first_frame_cameras_become_model_inputs():
    from pipelines.common import model_config

    cfg = compose(["benchmark.spec.features.first_frame_cameras=[front]"])
    spec = dataset_spec(cfg)
    model = model_config(cfg, spec, 9)
    assert model.image_keys == (
        "observation.images.front",
        "observation.images.wrist",
        "observation.images.front_first",
    )
    assert spec.features.image_features == model.image_keys[:2]  # stored cameras: unchanged
    assert model_config(compose([]), dataset_spec(compose([])), 9).image_keys == model.image_keys[:2]

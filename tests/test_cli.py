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


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_help_prints_its_usage(name, capsys):
    """`acot <command> --help` is help for every command, Hydra-composed and argparse ones alike, never a
    request to run (`acot submit --help` had been read as a command to submit)."""
    try:
        code = main([name, "--help"])
    except SystemExit as e:  # argparse's --help exits 0 after printing
        code = e.code
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"acot {name}" in captured.out and "error" not in captured.err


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


def test_unknown_spec_key_names_the_path(capsys):
    assert main(["stats", "benchmark.spec.fpz=3"]) == 2
    assert "Did you mean 'benchmark.spec.fps'" in capsys.readouterr().err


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

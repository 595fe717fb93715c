"""The `acot` console script: `acot <command> [key=value ...]`.

Every command composes the Hydra config in ``configs/`` with the given overrides (exactly like a Hydra app:
``acot train benchmark=libero model=full``), then its stage module turns the relevant part into typed configs
and calls the library. Hydra stops here: nothing below ``pipelines/`` sees a DictConfig.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import traceback
from pathlib import Path

# Offline, telemetry-free defaults; set before any of these libraries is imported.
for _key, _value in {
    "RAY_USAGE_STATS_ENABLED": "0",
    "DVC_NO_ANALYTICS": "1",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "HF_HUB_OFFLINE": "1",
    "MUJOCO_GL": "egl",
    "PYOPENGL_PLATFORM": "egl",
    # Under `uv run`, Ray would start every worker with the same `uv run` in the job's package directory,
    # which builds a fresh (with --no-sync: empty) environment there; workers run the driver's interpreter
    "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0",
}.items():
    os.environ.setdefault(_key, _value)

# name -> (stage module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": (
        "pipelines.collect",
        "run scripted experts in robosuite, write raw robomimic/LIBERO-layout HDF5",
    ),
    "convert": ("pipelines.convert", "convert raw HDF5 demos into a LeRobot v3 dataset"),
    "validate": (
        "pipelines.validate",
        "QA gate: check a LeRobot dataset against its benchmark's declarations",
    ),
    "stats": ("pipelines.stats", "exact normalisation statistics (state, actions, coarse actions)"),
    "model-info": ("pipelines.model_info", "parameter counts of a model preset, as JSON"),
    "import-checkpoint": (
        "pipelines.import_checkpoint",
        "an openpi / ACoT-VLA JAX checkpoint (orbax params/) -> an acot policy, or a checked pi0.5 model.init",
    ),
    "train": ("pipelines.train", "train a policy on Ray (DDP/FSDP2), EMA, checkpoints + resume, MLflow"),
    "rollout": (
        "pipelines.rollout",
        "closed-loop evaluation on Ray env workers: success rates, videos, MLflow",
    ),
    "openloop": (
        "pipelines.openloop",
        "open-loop evaluation on held-out LeRobot episodes (real-robot protocol): action MSE, MLflow",
    ),
    "serve": ("pipelines.serve", "serve a policy over websockets (openpi protocol) with safety clamps"),
    "report": (
        "pipelines.report",
        "one benchmark's report: dataset, training, evaluation, config and code version",
    ),
    "runs": (
        "pipelines.runs",
        "compare a benchmark's MLflow runs: params that differ, success, losses, wall time",
    ),
    "sweep": (
        "pipelines.sweep",
        "an Optuna study on Ray: trials train + evaluate, pruned from rank 0, resumable; MLflow, report",
    ),
    "check": ("pipelines.check", "can this machine run an external benchmark's stages (its data, its simulator)"),
    "gate": ("pipelines.gate", "run a DVC stage of an external benchmark, or write its placeholders when skipped"),
    "submit": ("pipelines.submit", "run an acot command on a Ray cluster as a Ray Job: `acot submit -- train ...`"),
    "jobs": ("pipelines.jobs", "list, follow and stop the Ray Jobs of a cluster"),
}

CONFIG_DIR = Path(os.environ.get("ACOT_CONFIG_DIR", Path(__file__).resolve().parents[1] / "configs"))


def compose(overrides: list[str]):
    """The composed config for these overrides, with ``recipe`` set to the recipe group's choice."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import ConfigCompositionException
    from omegaconf import open_dict

    from pipelines.schema import register

    if not (CONFIG_DIR / "config.yaml").is_file():
        raise ValueError(
            f"no Hydra config at {CONFIG_DIR}/config.yaml; set ACOT_CONFIG_DIR to the configs/ dir"
        )
    register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        try:
            cfg = hydra_compose(config_name="config", overrides=overrides, return_hydra_config=True)
        except ConfigCompositionException as e:
            hint = _did_you_mean(str(e), overrides, hydra_compose)
            if hint is None:
                raise
            raise ConfigCompositionException(f"{e}\n{hint}") from None
    with open_dict(cfg):
        choices = cfg.hydra.runtime.choices
        cfg.recipe = str(choices.get("recipe"))
        if cfg.get("sweep") is not None and "space" not in cfg.sweep:
            cfg.sweep.space = str(choices.get("sweep"))
        del cfg["hydra"]
    return cfg


def _did_you_mean(message: str, overrides: list[str], hydra_compose) -> str | None:
    """For "Could not override 'model.variantt'": the closest key of the config composed without it."""
    import difflib
    import re

    from omegaconf import DictConfig

    match = re.search(r"Could not override '([^']+)'", message)
    if match is None:
        return None
    bad = match.group(1)
    rest = [o for o in overrides if not o.lstrip("+~").startswith(bad + "=")]
    try:
        cfg = hydra_compose(config_name="config", overrides=rest)
    except Exception:
        return None

    def paths(node: DictConfig, prefix: str = "") -> list[str]:
        out = []
        for key in node:
            path = f"{prefix}{key}"
            child = node._get_node(key)
            out += paths(child, path + ".") if isinstance(child, DictConfig) else [path]
        return out

    parent = bad.rpartition(".")[0]
    options = [p for p in paths(cfg) if p.rpartition(".")[0] == parent] or paths(cfg)
    close = difflib.get_close_matches(bad, options, n=1, cutoff=0.6)
    return f"Did you mean {close[0]!r}?" if close else None


def file_overrides(arg: str) -> list[str]:
    """``@<file.yaml>[:<section>,...]`` -> that YAML mapping's leaves as plain-path overrides (``train.steps=100``),
    of the named top-level sections only when given. Null leaves are skipped (the recipe's value applies): how
    a DVC stage passes `params.yaml` knobs that `dvc exp run -S` may set, and how a sweep's best.yaml is
    applied as it is."""
    import yaml

    path, _, sections = arg[1:].partition(":")
    if not Path(path).is_file():
        raise ValueError(f"{arg}: no such file {path!r}")
    data = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping of config keys to values")
    if sections:
        missing = [k for k in sections.split(",") if k not in data]
        if missing:
            raise ValueError(f"{arg}: {path} has no section {missing[0]!r}")
        data = {k: data[k] for k in sections.split(",")}

    def leaves(node, prefix: str = "") -> list[str]:
        if isinstance(node, dict) and node:
            return [o for key, value in node.items() for o in leaves(value, f"{prefix}{key}.")]
        return [] if node is None or node == {} else [f"{prefix[:-1]}={hydra_value(node)}"]

    return leaves(data)


def hydra_value(value) -> str:
    """A Python value as Hydra's override grammar writes it."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{hydra_value(v)}" for k, v in value.items()) + "}"
    return "'" + str(value).replace("\\", "\\\\").replace("'", "\\'") + "'"


# Keys whose values are another language's text (MLflow's search syntax: spaces, quotes, operators), taken
# verbatim rather than parsed by Hydra's override grammar: `acot runs filter="params.x = 'y'"`.
RAW_STRING_KEYS = ("filter", "sort")


def _raw_string(override: str) -> str:
    key, sep, value = override.partition("=")
    if key in RAW_STRING_KEYS and sep and not (value.startswith(("'", '"')) and value.endswith(value[0])):
        return f"{key}={hydra_value(value)}"
    return override


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return (
        "usage: acot <command> [key=value ...]\n\ncommands:\n" + "\n".join(lines) + "\n\n"
        "`acot <command> --help` shows the command and its composed config. Overrides follow Hydra syntax:\n"
        "  acot collect benchmark=sim_lift collect.episodes_per_task=5 output=data/raw/sim_lift\n"
        "`@<file.yaml>[:<section>,...]` adds that file's keys as overrides (e.g. a sweep's best.yaml)."
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    command, overrides = argv[0], argv[1:]
    if command not in COMMANDS:
        import difflib

        close = difflib.get_close_matches(command, COMMANDS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        print(f"acot: unknown command {command!r}.{hint}\n\n{_usage()}", file=sys.stderr)
        return 2
    from pipelines.common import LOG_FORMAT

    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    module = importlib.import_module(COMMANDS[command][0])
    try:
        overrides = [o for arg in overrides for o in (file_overrides(arg) if arg.startswith("@") else [arg])]
        overrides = [_raw_string(o) for o in overrides]
        raw = getattr(module, "RAW_ARGS", False)  # its own options (argparse): --help is theirs
        if not raw and ("--help" in overrides or "-h" in overrides):
            from omegaconf import OmegaConf

            overrides = [o for o in overrides if o not in ("--help", "-h")]
            print(f"acot {command}: {(module.__doc__ or '').strip()}\n")
            print(
                "composed config (??? = not set here: the typed default or the model preset's value applies):\n"
            )
            print(OmegaConf.to_yaml(compose(overrides)))
            return 0
        if hasattr(module, "run_overrides"):  # a command that composes per task (sweep: one config a trial)
            result = module.run_overrides(overrides)
        else:
            result = module.main(compose(overrides))
        return int(result or 0)
    except ValueError as e:  # user-facing errors: a message, not a traceback
        if os.environ.get("ACOT_DEBUG"):
            traceback.print_exc()
        print(f"acot {command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        import yaml
        from hydra.errors import HydraException
        from mlflow.exceptions import MlflowException
        from omegaconf.errors import OmegaConfBaseException

        if isinstance(e, HydraException | OmegaConfBaseException | yaml.YAMLError):
            print(f"acot {command}: config error: {e}", file=sys.stderr)
            return 2
        if isinstance(e, MlflowException):  # e.g. a malformed `acot runs filter=`
            print(f"acot {command}: MLflow error: {e.message}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

"""Ray Jobs for acot commands: what is uploaded, the runtime environment, the job's metadata, its logs.

A job's working directory is the project (code, configs, uv.lock), never its data or outputs; the cluster runs
the locked environment it was built with (the image of infra/docker/Dockerfile, or the `uv sync --frozen` of the
launcher's setup), so the job only needs the code and the entrypoint `python -m pipelines.cli <command> ...
ray.address=auto`. Ray's uv integration is switched off in the job (RAY_ENABLE_UV_RUN_RUNTIME_ENV=0): it would
start every worker with `uv run` in the uploaded directory, building a fresh environment there.
"""

from __future__ import annotations

import fnmatch
import getpass
import os
import shlex
import subprocess
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

# Never uploaded (gitignore syntax, as Ray's excludes): data, outputs, caches, environments, tracking stores
# (mostly covered by .gitignore, which Ray honours as well; listed so a checkout without git behaves the same)
EXCLUDES = (
    *(
        f"/{top}"  # anchored: only the project's own (acot/data/ is code)
        for top in (
            ".git", ".venv", "data", "runs", "sweeps", "metrics", "reports", "outputs", "mlruns", "mlartifacts",
            "mlflow.db", ".dvc/cache", ".dvc/tmp", ".hf_home", ".gl", ".whl", "logs",
        )
    ),
    "__pycache__",
    "*.pyc",
    ".pytest_cache",
    ".ruff_cache",
)  # fmt: skip
RAY_PACKAGE_LIMIT = 512 * 2**20  # Ray Jobs refuses working_dir packages above 512 MiB
JOB_ENV = {
    "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0",
    # the job's env_vars and the driver's own ray.init runtime_env (acot.train.ray_trainer.runtime_env) name
    # the same variables; Ray refuses that unless told to merge them
    "RAY_OVERRIDE_JOB_RUNTIME_ENV": "1",
    "RAY_USAGE_STATS_ENABLED": "0",
    "HF_HUB_OFFLINE": "1",
    "MLFLOW_DISABLE_TELEMETRY": "true",
}
TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")


@dataclass(frozen=True)
class JobSpec:
    command: tuple[str, ...]  # the acot command and its overrides, e.g. ("train", "benchmark=sim", ...)
    project: Path
    env_vars: dict[str, str] = field(default_factory=dict)
    entrypoint_num_cpus: float = 0.0  # the driver only coordinates: it takes no training slot
    entrypoint_num_gpus: float = 0.0

    @property
    def entrypoint(self) -> str:
        args = [*self.command]
        if not any(a.startswith("ray.address=") for a in args):
            args.append("ray.address=auto")
        return "python -m pipelines.cli " + " ".join(shlex.quote(a) for a in args)

    def runtime_env(self) -> dict:
        return {
            "working_dir": str(self.project),
            "excludes": list(EXCLUDES),
            "env_vars": {**JOB_ENV, **self.env_vars},
        }


def package_files(project: Path) -> Iterator[Path]:
    """The files a job uploads: the project's, minus EXCLUDES and (in a git checkout) what git ignores."""
    ignored = _git_ignored(project)
    for root, dirs, files in os.walk(project):
        rel_root = Path(root).relative_to(project)
        dirs[:] = [
            d for d in dirs if not _excluded(rel_root / d) and str(rel_root / d) + "/" not in ignored
        ]
        for name in files:
            rel = rel_root / name
            if not _excluded(rel) and str(rel) not in ignored:
                yield project / rel


def check_package_size(project: Path, limit: int = RAY_PACKAGE_LIMIT) -> int:
    """-> bytes to upload; a clear error, before any upload, when Ray would refuse the package."""
    sizes = sorted(((p.stat().st_size, p) for p in package_files(project)), reverse=True)
    total = sum(s for s, _ in sizes)
    if total > limit:
        biggest = ", ".join(f"{p.relative_to(project)} ({s / 2**20:.0f} MiB)" for s, p in sizes[:3])
        raise ValueError(
            f"the job's working directory {project} is {total / 2**20:.0f} MiB, over Ray's "
            f"{limit / 2**20:.0f} MiB limit; largest: {biggest}. Move data and outputs out of the project, or "
            "list them in .gitignore / .rayignore"
        )
    return total


def metadata(spec: JobSpec, commit: str, dirty: bool) -> dict[str, str]:
    return {
        "acot_command": " ".join(spec.command)[:1000],
        "git_commit": commit,
        "git_dirty": str(dirty).lower(),
        "user": _user(),
        "submitted_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def submission_id(command: str) -> str:
    return f"acot-{command}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


def _excluded(rel: Path) -> bool:
    text = rel.as_posix()
    for pattern in EXCLUDES:
        if pattern.startswith("/"):
            if text == pattern[1:] or text.startswith(pattern[1:] + "/"):
                return True
        elif fnmatch.fnmatch(rel.name, pattern):
            return True
    return False


def _git_ignored(project: Path) -> set[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "--others", "--ignored", "--exclude-standard", "--directory"],
            cwd=project,
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired):
        return set()
    return set(out.stdout.splitlines()) if out.returncode == 0 else set()


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"

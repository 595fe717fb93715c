"""Submit an acot command to a Ray cluster as a Ray Job:
`acot submit [--address http://<head>:8265 | --profile <name>] [--no-wait] [--num-gpus N] -- <command> [overrides]`.

The command is composed here first (a config error fails before anything is uploaded), its MLflow tracking
URI checked from this machine and passed on, then the project (code, configs, uv.lock; never data, runs, sweeps,
.venv, caches) is uploaded as the job's working directory and `python -m pipelines.cli <command> ...
ray.address=auto` runs on the cluster's locked environment (acot/cluster/jobs.py). The job's driver takes no
CPU (`--num-cpus` changes it), so it never holds a training slot. Its logs stream here and the exit status is
the job's (0 SUCCEEDED, 1 FAILED or STOPPED), so a DVC stage or a script can use it; Ctrl-C asks whether to
stop the job or detach (without a terminal: stops it). `--no-wait` prints the job id and returns.

A tracked command (train, rollout, openloop, sweep) gets a parent MLflow run for the job (stage=job, tagged
with the submission id, the cluster and the command): the command's runs nest under it and its status follows
the job's (FINISHED / FAILED / KILLED), set when `acot submit` or `acot jobs status|logs --follow|stop` sees the
job end. A command line's own `mlflow.parent=` is kept instead.

The cluster's address: `--address`, else RAY_ADDRESS, else `--profile <name>` (configs/cluster/<name>.yaml). With
Ray token authentication (on by default in Ray 2.61) the token is read the way Ray reads it: RAY_AUTH_TOKEN,
RAY_AUTH_TOKEN_PATH, ~/.ray/auth_token. `acot jobs` lists, tails and stops jobs.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys

log = logging.getLogger(__name__)
RAW_ARGS = True  # options of its own before `--`; the acot command after it

TRACKED = ("train", "rollout", "openloop", "sweep")  # commands that log to MLflow


def parser(prog: str = "acot submit") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--address", help="the cluster's dashboard URL, http://<head>:8265 (default: RAY_ADDRESS)")
    p.add_argument("--profile", help="a cluster profile, configs/cluster/<name>.yaml")
    return p


def run_overrides(args: list[str]) -> int:
    if "--" in args:
        own, command = args[: args.index("--")], args[args.index("--") + 1 :]
    elif args[:1] in (["-h"], ["--help"]):  # its own usage, not a command to submit
        own, command = args, []
    else:
        own, command = [], args
    p = parser()
    p.add_argument("--no-wait", action="store_true", help="print the job id and return")
    p.add_argument("--num-cpus", type=float, default=0.0, help="CPUs the job's driver reserves (default 0)")
    p.add_argument("--num-gpus", type=float, default=0.0, help="GPUs the job's driver reserves (default 0)")
    opts = p.parse_args(own)
    if not command:
        raise ValueError("nothing to submit: acot submit [options] -- <command> [overrides], e.g. -- train ...")
    from pipelines.cli import COMMANDS

    if command[0] not in COMMANDS or command[0] in ("submit", "jobs"):
        raise ValueError(f"acot submit: {command[0]!r} is not an acot command to run on a cluster")
    return submit(command, opts)


def submit(command: list[str], opts) -> int:
    from acot.cluster.jobs import JobSpec, check_package_size, metadata, submission_id
    from pipelines.cli import CONFIG_DIR, compose
    from pipelines.tracking import git_version

    name, overrides = command[0], command[1:]
    cfg = compose(overrides)  # the command's config errors surface here, before any upload
    job_id, parent, uri = submission_id(name), None, None
    if name in TRACKED:
        from acot.train.tracking import check_tracking_uri
        from pipelines.tracking import tracking_config

        uri = tracking_config(cfg).tracking_uri  # the command line's mlflow.tracking_uri, else the default
        check_tracking_uri(uri)
        if not any(o.startswith("mlflow.tracking_uri=") for o in overrides):
            if uri.startswith("sqlite:"):
                log.warning("MLflow store %s is a file on this machine: the job sees it only on a shared path", uri)
            overrides = [*overrides, f"mlflow.tracking_uri={uri}"]
    client = connect(opts)  # before the job's run is created: an unreachable cluster leaves nothing behind
    if name in TRACKED and not any(o.lstrip("+").startswith("mlflow.parent=") for o in overrides):
        parent = job_run(cfg, job_id, client.get_address(), command)
        overrides = [*overrides, f"mlflow.parent={parent}"]
    project = CONFIG_DIR.parent
    spec = JobSpec(
        (name, *overrides),
        project,
        env_vars=_profile(opts).get("env_vars", {}),
        entrypoint_num_cpus=opts.num_cpus,
        entrypoint_num_gpus=opts.num_gpus,
    )
    commit, dirty = git_version()
    meta = metadata(spec, commit, dirty)
    if parent:
        meta.update(mlflow_run_id=parent, mlflow_tracking_uri=uri)
    logging.getLogger("ray._private.runtime_env.packaging").setLevel(logging.WARNING)  # a line per .gitignore
    try:
        size = check_package_size(project)
        job_id = _retry_while_starting(
            lambda: client.submit_job(
                entrypoint=spec.entrypoint,
                submission_id=job_id,
                runtime_env=spec.runtime_env(),
                metadata=meta,
                entrypoint_num_cpus=spec.entrypoint_num_cpus,
                entrypoint_num_gpus=spec.entrypoint_num_gpus or None,
            )
        )
    except BaseException as e:
        if parent:  # never submitted: the job's run says so instead of staying RUNNING
            _close_run(uri, parent, "FAILED", f"not submitted: {e}"[:500])
        raise
    print(f"submitted {job_id} ({size / 2**20:.1f} MiB uploaded): {spec.entrypoint}", file=sys.stderr)
    if opts.no_wait:
        print(job_id)
        return 0
    return follow(client, job_id)


def job_run(cfg, job_id: str, address: str, command: list[str]) -> str:
    """The job's parent run in the command's experiment (RUNNING until the job ends) -> its id."""
    from mlflow import MlflowClient

    from acot.train.tracking import experiment_id
    from pipelines.tracking import run_tags, tracking_config

    tracking = tracking_config(cfg)
    client = MlflowClient(tracking.tracking_uri)
    tags = {
        **run_tags(cfg, "job"),
        "ray.submission_id": job_id,
        "ray.address": address,
        "acot_command": " ".join(command)[:5000],
        "mlflow.note.content": f"Ray job {job_id} on {address}: acot {' '.join(command)}"[:5000],
    }
    run = client.create_run(experiment_id(client, tracking.experiment), run_name=f"job {job_id}", tags=tags)
    return run.info.run_id


JOB_RUN_STATUS = {"SUCCEEDED": "FINISHED", "FAILED": "FAILED", "STOPPED": "KILLED"}


def close_job_run(info) -> None:
    """The job's parent run (from its metadata) ended as the job did; a no-op for jobs without one."""
    meta = info.metadata or {}
    status = str(info.status)
    if meta.get("mlflow_run_id") and status in JOB_RUN_STATUS:
        try:
            _close_run(meta["mlflow_tracking_uri"], meta["mlflow_run_id"], JOB_RUN_STATUS[status], status)
        except Exception as e:  # the job's outcome stands; an unreachable tracking server only loses the tag
            log.warning("could not close the job's MLflow run %s: %s", meta["mlflow_run_id"], e)


def _close_run(uri: str, run_id: str, status: str, job_status: str) -> None:
    from mlflow import MlflowClient

    from acot.train.tracking import finish_run

    MlflowClient(uri).set_tag(run_id, "ray.job_status", job_status)
    finish_run(uri, run_id, status=status)


def _retry_while_starting(call, timeout_s: float = 90.0):
    """A cluster that has just started answers "No available agent to submit job" until its job agent is
    up: wait for it (bounded), rather than fail a submission to a healthy cluster."""
    import time

    deadline = time.time() + timeout_s
    while True:
        try:
            return call()
        except RuntimeError as e:
            if "No available agent" not in str(e) or time.time() > deadline:
                raise
            time.sleep(2)


def follow(client, job_id: str) -> int:
    """Stream the job's logs until it ends -> 0 when it SUCCEEDED, else 1."""
    try:
        asyncio.run(_tail(client, job_id))
    except KeyboardInterrupt:
        if _ask_stop(job_id):
            client.stop_job(job_id)
            print(f"\nstopping {job_id}", file=sys.stderr)
        else:
            print(f"\ndetached; the job goes on: acot jobs logs {job_id} / acot jobs stop {job_id}", file=sys.stderr)
            return 0
    return exit_status(client, job_id)


def exit_status(client, job_id: str, timeout_s: float = 60.0) -> int:
    import time

    deadline = time.time() + timeout_s
    info = client.get_job_info(job_id)
    while str(info.status) not in ("SUCCEEDED", "FAILED", "STOPPED") and time.time() < deadline:
        time.sleep(1)
        info = client.get_job_info(job_id)
    status = str(info.status)
    close_job_run(info)
    print(f"job {job_id} {status}" + (f": {info.message}" if status != "SUCCEEDED" and info.message else ""), file=sys.stderr)
    return 0 if status == "SUCCEEDED" else 1


async def _tail(client, job_id: str) -> None:
    async for lines in client.tail_job_logs(job_id):
        print(lines, end="", flush=True)


def _ask_stop(job_id: str) -> bool:
    if not sys.stdin.isatty():
        return True
    try:
        answer = input(f"\nstop the job {job_id} [s] or detach [d]? ").strip().lower()
    except (EOFError, KeyboardInterrupt):
        return True
    return not answer.startswith("d")


def connect(opts):
    """A JobSubmissionClient for the cluster the options name (the auth token is Ray's to add)."""
    from ray.exceptions import AuthenticationError
    from ray.job_submission import JobSubmissionClient

    address = opts.address or os.environ.get("RAY_ADDRESS") or _profile(opts).get("address")
    if not address:
        raise ValueError(
            "no cluster to submit to: pass --address http://<head>:8265, set RAY_ADDRESS, or --profile <name> "
            "(configs/cluster/<name>.yaml)"
        )
    if "://" not in address:
        raise ValueError(f"cluster address {address!r}: Ray Jobs needs the dashboard URL, http://<head>:8265")
    try:
        return JobSubmissionClient(address)
    except AuthenticationError:
        raise ValueError(
            f"{address} requires a Ray auth token and none was found: copy the cluster's token to "
            "~/.ray/auth_token (`ray get-auth-token` on the head), or set RAY_AUTH_TOKEN / RAY_AUTH_TOKEN_PATH"
        ) from None
    except ConnectionError as e:
        raise ValueError(f"cannot reach the Ray cluster at {address}: {e}") from None
    except RuntimeError as e:  # the SDK wraps HTTP errors; a 401 names authentication
        if "401" in str(e) or "uthenticat" in str(e):
            raise ValueError(
                f"{address} refused the Ray auth token: use the cluster's own (`ray get-auth-token` on the head) "
                "in ~/.ray/auth_token or RAY_AUTH_TOKEN"
            ) from None
        raise ValueError(f"cannot reach the Ray cluster at {address}: {e}") from None


def _profile(opts) -> dict:
    if not getattr(opts, "profile", None):
        return {}
    import yaml

    from pipelines.cli import CONFIG_DIR

    path = CONFIG_DIR / "cluster" / f"{opts.profile}.yaml"
    if not path.is_file():
        names = sorted(p.stem for p in (CONFIG_DIR / "cluster").glob("*.yaml"))
        raise ValueError(f"no cluster profile {opts.profile!r} ({path}); profiles: {', '.join(names) or 'none'}")
    data = yaml.safe_load(path.read_text()) or {}
    unknown = set(data) - {"address", "env_vars"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}; a profile has address: and env_vars:")
    return data

"""Ray Jobs of a cluster: `acot jobs [--address URL | --profile NAME] [list | status <id> | logs <id> [--follow] |
stop <id>]` (list by default). The address and the auth token are found as for `acot submit`."""

from __future__ import annotations

import sys

from pipelines.submit import close_job_run, connect, exit_status, follow, parser

RAW_ARGS = True  # argparse options, not Hydra overrides


def run_overrides(args: list[str]) -> int:
    p = parser("acot jobs")
    p.add_argument("action", nargs="?", default="list", choices=["list", "status", "logs", "stop"])
    p.add_argument("job_id", nargs="?")
    p.add_argument("--follow", action="store_true", help="logs: stream until the job ends")
    opts = p.parse_args(args)
    client = connect(opts)
    if opts.action == "list":
        jobs = sorted(client.list_jobs(), key=lambda j: j.start_time or 0)
        print(f"{'submission id':<44} {'status':<10} {'commit':<9} command")
        for job in jobs:
            meta = job.metadata or {}
            commit = (meta.get("git_commit") or "")[:8] + ("*" if meta.get("git_dirty") == "true" else "")
            print(f"{job.submission_id or job.job_id:<44} {str(job.status):<10} {commit:<9} {meta.get('acot_command', job.entrypoint)}")
        return 0
    if not opts.job_id:
        raise ValueError(f"acot jobs {opts.action} needs a job id (acot jobs list shows them)")
    if opts.action == "status":
        info = client.get_job_info(opts.job_id)
        close_job_run(info)  # a --no-wait job's MLflow run ends when someone sees the job end
        print(f"{opts.job_id} {info.status}" + (f": {info.message}" if info.message else ""))
        return 0
    if opts.action == "logs":
        if opts.follow:
            return follow(client, opts.job_id)
        print(client.get_job_logs(opts.job_id), end="")
        return 0
    client.stop_job(opts.job_id)
    print(f"stopping {opts.job_id}", file=sys.stderr)
    return exit_status(client, opts.job_id)

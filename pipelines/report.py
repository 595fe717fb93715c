"""One benchmark's report, the DAG's last stage: `acot report benchmark=<b> output=reports/<b>`.

Reads what the stages wrote (the `reporting` section of configs/config.yaml names the files: the DVC
pipeline's layout) and writes

    <output>/report.md            dataset facts (episodes, frames, QA findings), training (steps, wall time,
                                  samples/s, final losses, curves), evaluation (success per task with Wilson
                                  intervals, the expert / random reference rows, episode lengths, latency, the
                                  episode videos) and the exact config and code version (git commit, dvc.lock)
    <output>/report.html          the same page as HTML (images and links relative, so the directory stands alone)
    <output>/loss_curves.png      copied from the run
    metrics/<b>/summary.json      the same numbers as JSON (`dvc metrics show` / `diff`, `dvc exp show`)
    metrics/plots/train_curve/<b>.csv   step, losses, validation   } `dvc plots show`: dvc.yaml's top-level
    metrics/plots/success/<b>.csv       task, success rate         } plots, one chart per benchmark

A real-robot benchmark's evaluation is its open-loop scores; a missing evaluation (a stage not run) is reported
as missing, not guessed; an external benchmark that `acot check` found unrunnable gets a report saying what is
missing (and empty plots), and its placeholders are not read as results.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from acot.jsonio import write_json
from acot.train.tracking import read_history
from pipelines.common import plain, required_path
from pipelines.tracking import git_version

log = logging.getLogger(__name__)
CURVE_KEYS = ("loss", "action_flow", "ear_flow", "aux", "val/loss", "val/action_mse")


def _load(path: str | None) -> dict[str, Any] | None:
    """A stage's JSON, or None where the stage did not run or was skipped (a gate placeholder)."""
    from pipelines.gate import placeholder_reason

    if not path or not Path(path).is_file() or placeholder_reason(Path(path)):
        return None
    return json.loads(Path(path).read_text())


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _ci(ci: list[float] | None) -> str:
    return "" if not ci else f" ({100 * ci[0]:.1f}-{100 * ci[1]:.1f}%)"


def summarize(benchmark: str, recipe: str, inputs: dict[str, Any]) -> dict[str, Any]:
    """The report's numbers, taken from the stages' own files (nothing recomputed but sums and ratios)."""
    collect, convert, qa = (_load(inputs.get(k)) for k in ("collect", "convert", "qa"))
    train, rollout = _load(inputs.get("train_metrics")), _load(inputs.get("rollout"))
    openloop, check = _load(inputs.get("openloop")), _load(inputs.get("check"))
    commit, dirty = git_version()
    lock = Path("dvc.lock")  # DVC runs the stage in the project root
    summary: dict[str, Any] = {
        "benchmark": benchmark,
        "recipe": recipe,
        "git_commit": commit,
        "git_dirty": dirty,
        "dvc_lock_sha256": hashlib.sha256(lock.read_bytes()).hexdigest() if lock.is_file() else None,
        "dataset": None,
        "training": None,
        "evaluation": None,
        "openloop": None,
        "references": {},
        "skipped": None if check is None or check["available"] else check["missing"],
    }
    if convert or qa:
        summary["dataset"] = {
            "episodes": (qa or convert)["num_episodes" if qa else "episodes"],
            "frames": (qa or {}).get("num_frames", (convert or {}).get("frames")),
            "qa_errors": None if qa is None else qa["num_errors"],
            "qa_warnings": None if qa is None else qa["num_warnings"],
            "collected": None
            if collect is None
            else {"episodes": collect["episodes"], "successes": collect["successes"]},
        }
    if train:
        keys = (
            "final_step",
            "loss",
            "action_flow",
            "ear_flow",
            "aux",
            "samples_per_s",
            "wall_seconds",
            "resumes",
        )
        summary["training"] = {k: train.get(k) for k in keys}
    if rollout:
        summary["evaluation"] = _evaluation(rollout)
    if openloop:
        keys = ("mse", "chunk_start_l2", "gripper_accuracy", "mse_per_dim", "frames")
        summary["openloop"] = {k: openloop.get(k) for k in keys} | {"episodes": len(openloop["episodes"])}
    for name, path in (inputs.get("references") or {}).items():
        reference = _load(path)
        if reference:
            summary["references"][name] = _evaluation(reference)
    return summary


def _evaluation(rollout: dict[str, Any]) -> dict[str, Any]:
    return {
        "method": rollout["method"],
        "episodes": rollout["episodes"],
        "success_rate": rollout["success_rate"],
        "success_ci95": rollout["success_ci95"],
        "mean_episode_length": rollout["mean_episode_length"],
        "policy_latency_ms": rollout.get("policy_latency_ms", {}),
        "per_task": {
            task: {
                k: m[k]
                for k in ("successes", "episodes", "success_rate", "success_ci95", "mean_episode_length")
            }
            for task, m in rollout["per_task"].items()
        },
    }


def markdown(summary: dict[str, Any], videos: list[Path], out_dir: Path, curves: Path | None) -> str:
    b = summary["benchmark"]
    lines = [
        f"# {b}: report",
        "",
        f"Recipe `{summary['recipe']}`, code `{summary['git_commit'][:12]}`"
        + (" (uncommitted changes)" if summary["git_dirty"] else "")
        + f", dvc.lock sha256 `{(summary['dvc_lock_sha256'] or 'n/a')[:12]}`.",
        "",
    ]
    if summary["skipped"]:
        lines += ["**Skipped**: this machine cannot run the benchmark's stages yet (`acot check`):", ""]
        lines += [f"- {m}" for m in summary["skipped"]] + [""]
    d = summary["dataset"]
    lines += ["## Dataset", ""]
    if d is None:
        lines += ["No dataset stages ran.", ""]
    else:
        lines += [
            f"- {d['episodes']} episodes, {d['frames']} frames; QA: {d['qa_errors']} errors, {d['qa_warnings']} warnings"
        ]
        if d["collected"]:
            lines += [
                f"- collected: {d['collected']['successes']} of {d['collected']['episodes']} expert episodes kept"
            ]
        lines += [""]
    t = summary["training"]
    lines += ["## Training", ""]
    if t is None:
        lines += ["No training ran.", ""]
    else:
        aux = "" if t["aux"] is None else f", conditioning {t['aux']:.4f}"
        lines += [
            f"- {t['final_step']} steps in {t['wall_seconds'] / 60:.1f} min ({t['samples_per_s']:.1f} samples/s,"
            f" {t['resumes']} resumes)",
            f"- final loss {t['loss']:.4f} (action {t['action_flow']:.4f}, EAR "
            + ("n/a" if t["ear_flow"] is None else f"{t['ear_flow']:.4f}")
            + f"{aux})",
        ]
        if curves is not None:
            lines += ["", f"![training curves]({curves.relative_to(out_dir)})"]
        lines += [""]
    lines += ["## Evaluation", ""]
    rows = [("policy", summary["evaluation"])] + list(summary["references"].items())
    o = summary["openloop"]
    if o is not None:
        grip = "n/a" if o["gripper_accuracy"] is None else _pct(o["gripper_accuracy"])
        lines += [
            f"Open loop on {o['episodes']} held-out episodes ({o['frames']} frames): chunk MSE {o['mse']:.4g}, "
            f"first-action L2 {o['chunk_start_l2']:.4g}, gripper accuracy {grip}.",
            "",
        ]
    elif summary["evaluation"] is None:
        lines += ["No evaluation ran (a real-robot benchmark is scored open loop: `acot openloop`).", ""]
    tasks = sorted({task for _, e in rows if e for task in e["per_task"]})
    if any(e for _, e in rows):
        lines += [
            "| | " + " | ".join(tasks) + " | suite (Wilson 95%) | mean length |",
            "|---" * (len(tasks) + 3) + "|",
        ]
    for name, e in rows:
        if e is None:
            continue
        cells = [
            f"{e['per_task'][t]['successes']}/{e['per_task'][t]['episodes']}" if t in e["per_task"] else ""
            for t in tasks
        ]
        lines += [
            f"| {name} | " + " | ".join(cells) + f" | {_pct(e['success_rate'])}{_ci(e['success_ci95'])} "
            f"| {e['mean_episode_length']:.0f} |"
        ]
    latency = (summary["evaluation"] or {}).get("policy_latency_ms") or {}
    if latency:
        lines += [
            "",
            f"Policy latency per chunk: p50 {latency.get('p50', 0):.0f} ms, p95 {latency.get('p95', 0):.0f} ms.",
        ]
    if videos:
        lines += ["", "Episode videos: " + ", ".join(f"[{v.parent.name}/{v.name}]({v})" for v in videos)]
    lines += [
        "",
        "Effective config of the training run: `config.yaml` beside its policy (also in MLflow).",
        "",
    ]
    return "\n".join(lines)


def write_csvs(summary: dict[str, Any], run_dir: Path | None, curve_csv: Path, success_csv: Path) -> None:
    """The plot data (empty tables where nothing ran: DVC draws an empty chart, not an error)."""
    history = read_history(run_dir) if run_dir is not None and summary["training"] else {}
    steps = sorted({s for k in CURVE_KEYS for s, _ in history.get(k, [])})
    curve_csv.parent.mkdir(parents=True, exist_ok=True)
    success_csv.parent.mkdir(parents=True, exist_ok=True)
    with curve_csv.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", *CURVE_KEYS])
        values = {k: dict(history.get(k, [])) for k in CURVE_KEYS}
        for step in steps:
            writer.writerow([step, *(values[k].get(step, "") for k in CURVE_KEYS)])
    with success_csv.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "success_rate"])
        for task, m in ((summary["evaluation"] or {}).get("per_task") or {}).items():
            writer.writerow([task, m["success_rate"]])


def html(page: str, title: str) -> str:
    """The Markdown report as a standalone HTML page (tables on: the results are tables)."""
    from html import escape

    from markdown_it import MarkdownIt

    body = MarkdownIt("commonmark", {"html": False}).enable("table").render(page)  # findings may hold "<...>"
    style = (
        "body{font-family:system-ui,sans-serif;max-width:60rem;margin:2rem auto;padding:0 1rem}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.25rem .5rem;text-align:right}"
        "td:first-child,th:first-child{text-align:left}img{max-width:100%}"
    )
    return (
        f'<!doctype html>\n<html><head><meta charset="utf-8"><title>{escape(title)}</title>'
        f"<style>{style}</style></head>\n<body>\n{body}</body></html>\n"
    )


def main(cfg: DictConfig) -> int:
    out_dir = required_path(cfg, "output", example=f"reports/{cfg.benchmark.name}")
    inputs = plain(cfg.reporting)
    metrics_dir = Path(inputs.pop("metrics_dir"))
    curve_csv, success_csv = Path(inputs.pop("train_curve")), Path(inputs.pop("success"))
    run_dir = Path(inputs["run"]) if inputs.get("run") else None
    # (the stage's tracked copy of <run>/metrics.json: a DVC checkout restores it with the policy)
    summary = summarize(str(cfg.benchmark.name), str(cfg.get("recipe")), inputs)
    out_dir.mkdir(parents=True, exist_ok=True)
    curves = None
    if run_dir is not None and summary["training"] and (run_dir / "loss_curves.png").is_file():
        curves = out_dir / "loss_curves.png"
        shutil.copyfile(run_dir / "loss_curves.png", curves)
    video_root = Path(inputs["videos"]) if inputs.get("videos") else None
    videos = sorted(video_root.rglob("*.mp4")) if video_root and video_root.is_dir() else []
    links = [Path(os.path.relpath(v, out_dir)) for v in videos]
    page = markdown(summary, links, out_dir, curves)
    (out_dir / "report.md").write_text(page)
    (out_dir / "report.html").write_text(html(page, f"{cfg.benchmark.name}: report"))
    write_json(metrics_dir / "summary.json", summary)
    write_csvs(summary, run_dir, curve_csv, success_csv)
    log.info("report: %s, %s", out_dir / "report.md", metrics_dir / "summary.json")
    return 0

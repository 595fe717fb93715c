"""Run a stage of an external benchmark only when `acot check` found what it needs:
`acot gate [--needs train|eval] <check.json> <output> [<output> ...] -- <command> [overrides]`.

Nothing the stage needs is missing (`--needs train`: the dataset and init weights, for validate / stats /
train; `eval`, the default: those and the simulator): runs `acot <command> [overrides]` and returns its exit
status. Otherwise: prints what is missing and writes a placeholder at each `<output>` the stage declares to DVC
(a path ending in `/` is a directory, which gets a SKIPPED.json; a file gets one JSON line whose first key is
"skipped"), so `dvc repro` goes on with the other benchmarks instead of failing on absent data. A placeholder
is never mistaken for a result: every acot input path refuses one with the reason (pipelines.common.
required_path), and the benchmark's report says it was skipped and why.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

RAW_ARGS = True  # its own arguments, then an acot command after `--`
SKIPPED = "SKIPPED.json"  # the placeholder inside a skipped stage's output directory
_MARK = b'{"skipped": true'  # how a placeholder file starts (checked without reading a large file)


def placeholder_reason(path: Path) -> str | None:
    """Why ``path`` is a skipped stage's placeholder, or None when it is a real output."""
    if path.is_dir():
        marker = path / SKIPPED
        return json.loads(marker.read_text()).get("reason", "skipped") if marker.is_file() else None
    if path.is_file():
        with path.open("rb") as f:
            if f.read(len(_MARK)) != _MARK:
                return None
        return json.loads(path.read_text()).get("reason", "skipped")
    return None


def read_verdict(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ValueError(f"{path} does not exist: `acot check` writes it (dvc.yaml ext_check@<benchmark>)")
    verdict = json.loads(path.read_text())
    if "available" not in verdict or "missing_for" not in verdict:
        raise ValueError(f"{path} is not a verdict of `acot check`: rerun it (dvc repro ext_check@<benchmark>)")
    return verdict


def write_placeholders(outputs: list[str], record: dict[str, Any]) -> None:
    text = json.dumps(record) + "\n"  # one line, "skipped" first, as placeholder_reason reads it
    for out in outputs:
        path = Path(out) / SKIPPED if out.endswith("/") else Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)  # never half a placeholder


USAGE = "usage: acot gate [--needs train|eval] <check.json> [<output> ...] -- <command> [overrides]"


def run_overrides(args: list[str]) -> int:
    if args[:1] in (["-h"], ["--help"]):
        print(f"{USAGE}\n\n{(__doc__ or '').strip()}")
        return 0
    if "--" not in args or args.index("--") == len(args) - 1:
        raise ValueError(USAGE)
    split = args.index("--")
    p = argparse.ArgumentParser(prog="acot gate", add_help=False)
    p.add_argument("--needs", choices=["train", "eval"], default="eval")
    p.add_argument("verdict", nargs="?")
    p.add_argument("outputs", nargs="*")
    opts = p.parse_args(args[:split])
    if not opts.verdict:
        raise ValueError(USAGE)
    command = args[split + 1 :]
    verdict = read_verdict(Path(opts.verdict))
    missing = verdict["missing_for"][opts.needs]
    if not missing:
        from pipelines.cli import main

        return main(command)
    reason = f"{verdict['benchmark']} skipped: " + "; ".join(missing)
    record = {"skipped": True, "benchmark": verdict["benchmark"], "stage": command[0], "reason": reason}
    write_placeholders(opts.outputs, record)
    print(f"acot {command[0]}: {reason} (placeholders: {', '.join(opts.outputs) or 'none'})", file=sys.stderr)
    return 0

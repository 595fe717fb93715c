#!/usr/bin/env bash
# Wheels the GPU check's pi05 peer needs on a device machine, whose image has torch, transformers' own deps and
# huggingface-hub but neither LeRobot nor the registry: downloaded here into .whl/ (ignored by git, carried with
# `carry: [".whl"]`, ~20 MB), installed there by benchmarks/gpu_check.sh with pip --no-index --target.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="${1:-$ROOT/.whl}"
mkdir -p "$DEST"
# shellcheck source=/dev/null
source "$ROOT/scripts/env.sh" >/dev/null
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform any -d "$DEST" \
  lerobot==0.6.1 transformers==5.5.4 tokenizers==0.22.2 regex==2026.12.10 draccus==0.11.6 mergedeep==1.3.4 \
  toml==0.10.2 typing-inspect==0.9.0 mypy-extensions==1.2.0 gymnasium==1.4.0 \
  farama-notifications==0.0.6 cloudpickle==3.1.3 termcolor==3.4.0
ls -1 "$DEST"

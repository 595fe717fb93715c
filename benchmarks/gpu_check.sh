#!/usr/bin/env bash
# The GPU check, one call: acot's chunk latency (eager, compiled, CUDA-graphed) and train step for baseline and
# ear_iar, LeRobot's pi05 as the peer on the same card, merged into one JSON (benchmarks/gpu_report.py).
#   bash benchmarks/gpu_check.sh --device cuda --preset full --output gpu_check.json [--site DIR] [--quick]
#   bash benchmarks/gpu_check.sh --device cpu --preset tiny --output dry.json --quick      (the dry run a test runs)
# --site DIR: a directory on PYTHONPATH for the pi05 peer only (LeRobot + transformers; on a device machine, the
# wheels of benchmarks/gpu_wheels.sh installed with pip --target); without it, where `lerobot.policies.pi05`
# does not import, a side directory is made here with uv (~/.cache/acot/pi05-site). Budget on one H100: < 8 min.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEVICE=cuda PRESET=full OUTPUT="" SITE="" QUICK=0
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --preset) PRESET="$2"; shift 2 ;;
    --output) OUTPUT="$2"; shift 2 ;;
    --site) SITE="$2"; shift 2 ;;
    --quick) QUICK=1; shift ;;
    *) echo "gpu_check: unknown option $1 (see the header of $0)" >&2; exit 2 ;;
  esac
done
[ -n "$OUTPUT" ] || { echo "gpu_check: --output <json> is required" >&2; exit 2; }
OUTPUT="$(realpath -m "$OUTPUT")"  # scripts/env.sh, sourced below, changes directory
if [ -n "${ACOT_CHECK_PYTHON:-}" ]; then CHECK_PY="$ACOT_CHECK_PYTHON"  # the project's venv here, the image's python3 there
elif [ -x "$ROOT/.venv/bin/python" ]; then CHECK_PY="$ROOT/.venv/bin/python"
else CHECK_PY="$(command -v python3)"; fi
WORK="$(mktemp -d)"; trap 'rm -rf "$WORK"' EXIT
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
ROUNDS=30 STEPS=5 PEER_SIZE=full MODES="none default"
[ "$DEVICE" = cpu ] || MODES="none default graphs"
if [ "$QUICK" = 1 ]; then ROUNDS=3 STEPS=2; fi
[ "$PRESET" = tiny ] && PEER_SIZE=tiny
echo "== 1/3 acot train step and eager chunk ($PRESET on $DEVICE)"
"$CHECK_PY" "$ROOT/benchmarks/model_speed.py" --preset "$PRESET" --device "$DEVICE" --variants baseline ear_iar \
  --batch-size 8 --steps "$STEPS" --chunks "$STEPS" --warmup 1 --output "$WORK/model_speed.json"
echo "== 2/3 acot chunk latency: $MODES"
# shellcheck disable=SC2086
"$CHECK_PY" "$ROOT/benchmarks/chunk_compile.py" --preset "$PRESET" --device "$DEVICE" --variants baseline ear_iar \
  --modes $MODES --batches 1 --rounds "$ROUNDS" --output "$WORK/chunk_compile.json"
echo "== 3/3 the peer: LeRobot pi05 ($PEER_SIZE)"
if [ -z "$SITE" ] && ! "$CHECK_PY" -c "import transformers, lerobot.policies.pi05.modeling_pi05" 2>/dev/null; then
  if [ -d "$ROOT/.whl" ]; then  # a device machine: the wheels of benchmarks/gpu_wheels.sh, carried along
    SITE=/tmp/acot-pi05-site
    "$CHECK_PY" -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "$ROOT"/.whl/*.whl
  fi
fi
if [ -z "$SITE" ] && ! "$CHECK_PY" -c "import transformers, lerobot.policies.pi05.modeling_pi05" 2>/dev/null; then
  SITE="${XDG_CACHE_HOME:-$HOME/.cache}/acot/pi05-site"
  if [ ! -f "$SITE/.acot-ok" ]; then  # LeRobot's `pi` extra beside the locked venv, without touching it
    # shellcheck source=/dev/null
    source "$ROOT/scripts/env.sh" >/dev/null
    "${UV[@]}" pip install --quiet --target "$SITE" --python "$CHECK_PY" --no-deps \
      "transformers==5.5.4" "tokenizers==0.22.2" "regex==2026.12.10" >&2
    touch "$SITE/.acot-ok"
  fi
fi
PYTHONPATH="${SITE:+$SITE:}$PYTHONPATH" "$CHECK_PY" "$ROOT/benchmarks/pi05_speed.py" --device "$DEVICE" \
  --size "$PEER_SIZE" --rounds "$ROUNDS" --warmup 1 --output "$WORK/pi05.json"
"$CHECK_PY" "$ROOT/benchmarks/gpu_report.py" --device "$DEVICE" --preset "$PRESET" --model-speed "$WORK/model_speed.json" \
  --chunk-compile "$WORK/chunk_compile.json" --pi05 "$WORK/pi05.json" --output "$OUTPUT"

# Sourced by scripts/repro and scripts/test: find Python 3.12, bootstrap uv and the locked .venv if missing,
# and set the offline / telemetry-free environment the project runs in.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

find_python() {
  for candidate in "${ACOT_PYTHON:-}" "$(command -v pyenv >/dev/null 2>&1 && echo "$(pyenv root)/versions/3.12.1/bin/python")" \
                   "$HOME/.pyenv/versions/3.12.1/bin/python" "$(command -v python3.12 || true)"; do
    if [ -n "$candidate" ] && [ -x "$candidate" ] && "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      echo "$candidate"; return 0
    fi
  done
  echo "error: Python 3.12 not found; install it or set ACOT_PYTHON=/path/to/python3.12" >&2
  return 1
}

PY="$(find_python)"
export UV_PYTHON_DOWNLOADS=never UV_PYTHON="$PY" UV_COMPILE_BYTECODE=1  # PYTHONDONTWRITEBYTECODE environments would recompile torch (~40 s) in every process
unset PYTHONDONTWRITEBYTECODE
if command -v uv >/dev/null 2>&1 && uv --version >/dev/null 2>&1; then
  UV=(uv)
else
  if ! "$PY" -m uv --version >/dev/null 2>&1; then
    echo "bootstrap: installing uv for $PY" >&2
    "$PY" -m pip install --quiet "uv==0.13.15"
  fi
  UV=("$PY" -m uv)
fi
# Sync the locked .venv only when uv.lock / pyproject.toml changed since the last sync (a stamp in .venv): the
# check itself costs seconds, which a no-op `scripts/repro` should not pay.
LOCK_STAMP="$(cat uv.lock pyproject.toml | sha256sum | cut -c1-16)"
if [ ! -x .venv/bin/python ] || [ "$(cat .venv/.acot-lock 2>/dev/null)" != "$LOCK_STAMP" ]; then
  [ -x .venv/bin/python ] || echo "bootstrap: creating .venv from uv.lock (the first run downloads torch, ~3 GB)" >&2
  "${UV[@]}" sync --frozen --quiet
  echo "$LOCK_STAMP" > .venv/.acot-lock
fi

export PATH="$ROOT/.venv/bin:$PATH"
export RAY_USAGE_STATS_ENABLED=0 DVC_NO_ANALYTICS=1 MLFLOW_DISABLE_TELEMETRY=true HF_HUB_OFFLINE=1
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
export HF_LEROBOT_HOME="${HF_LEROBOT_HOME:-$ROOT/.hf_home/lerobot}"

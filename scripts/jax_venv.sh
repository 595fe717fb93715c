#!/usr/bin/env bash
# The JAX venv of the parity harness (benchmarks/parity_official.py): the official ACoT-VLA code's own
# dependencies, apart from the project's locked .venv (which never imports jax). Created once with uv, then
# reused while its pins are unchanged; prints the venv's python on the last line of stdout.
#   ACOT_JAX_VENV   where it lives (default: ~/.cache/acot/jax-venv; outside the repo, so clones share it)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${ACOT_JAX_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/acot/jax-venv}"
# Pins that run the official code on Python 3.12 (shared/reference/environment-notes.md)
PINS=(jax==0.5.3 jaxlib==0.5.3 flax==0.10.2 einops==0.8.2 jaxtyping==0.2.36 beartype==0.19.0 augmax==0.4.1
      orbax-checkpoint==0.11.13 "numpy<2" matplotlib typing_extensions ml_collections)
STAMP="$(printf '%s\n' "${PINS[@]}" | sha256sum | cut -c1-16)"
if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.acot-pins" 2>/dev/null)" = "$STAMP" ]; then
  echo "$VENV/bin/python"; exit 0
fi
# shellcheck source=/dev/null
source "$ROOT/scripts/env.sh" >/dev/null  # Python 3.12 ($PY) and uv ("${UV[@]}"), as the project's venv
echo "jax venv: creating $VENV (once; ~1 min)" >&2
rm -rf "$VENV"
mkdir -p "$(dirname "$VENV")"
"${UV[@]}" venv --quiet --python "$PY" "$VENV" >&2
"${UV[@]}" pip install --quiet --python "$VENV/bin/python" "${PINS[@]}" >&2
"$VENV/bin/python" -c "import jax, flax, orbax.checkpoint" >&2
echo "$STAMP" > "$VENV/.acot-pins"
echo "$VENV/bin/python"

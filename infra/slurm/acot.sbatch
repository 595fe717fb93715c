#!/usr/bin/env bash
# An acot command on a SLURM allocation: a Ray head on the first node, one Ray worker per other node (srun),
# the command with ray.address=auto once every node has joined, Ray stopped at the end.
#   sbatch --nodes=4 infra/slurm/acot.sbatch train benchmark=libero ray.use_gpu=true ray.num_workers=16 \
#     dataset=/shared/data/lerobot/libero stats=/shared/data/stats/libero.json output=/shared/runs/libero
# Run it from the project root on a shared file system: every node runs the same checkout and its locked
# environment (.venv, built once with `uv sync --frozen`), and run directories must be visible to all nodes.
#SBATCH --job-name=acot
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=32
#SBATCH --mem=0
#SBATCH --time=72:00:00
#SBATCH --output=logs/acot-%j.out
set -euo pipefail

if [[ $# -eq 0 ]]; then
  echo "usage: sbatch infra/slurm/acot.sbatch <acot command> [overrides ...]" >&2
  exit 2
fi

PROJECT=${ACOT_PROJECT:-$PWD}
VENV=${ACOT_VENV:-$PROJECT/.venv}
PORT=${ACOT_RAY_PORT:-6379}
export PATH="$VENV/bin:$PATH"
export RAY_ENABLE_UV_RUN_RUNTIME_ENV=0 RAY_USAGE_STATS_ENABLED=0 HF_HUB_OFFLINE=1
# Token authentication: the same token on every node (~/.ray/auth_token on a shared home, or RAY_AUTH_TOKEN)
export RAY_AUTH_MODE=${RAY_AUTH_MODE:-token}
if [[ "$RAY_AUTH_MODE" == token && -z "${RAY_AUTH_TOKEN:-}" && ! -s "${RAY_AUTH_TOKEN_PATH:-$HOME/.ray/auth_token}" ]]; then
  echo "Ray token authentication is on but no token was found: run 'ray get-auth-token --generate' once" \
       "(the token lands in ~/.ray/auth_token), or set RAY_AUTH_TOKEN / RAY_AUTH_MODE=disabled" >&2
  exit 2
fi

mapfile -t NODES < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
HEAD=${NODES[0]}
HEAD_IP=$(srun --nodes=1 --ntasks=1 -w "$HEAD" hostname --ip-address | awk '{print $1}')
ADDRESS="$HEAD_IP:$PORT"
CPUS=${SLURM_CPUS_PER_TASK:-1}
GPUS=${SLURM_GPUS_PER_NODE:-0}
GPUS=${GPUS##*:}   # "a100:4" -> 4

cleanup() {
  echo "stopping Ray on ${#NODES[@]} nodes"
  srun --overlap --nodes="${#NODES[@]}" --ntasks="${#NODES[@]}" ray stop --force > /dev/null 2>&1 || true
}
trap cleanup EXIT

echo "Ray head on $HEAD ($ADDRESS), workers on ${NODES[*]:1}"
srun --nodes=1 --ntasks=1 -w "$HEAD" \
  ray start --head --node-ip-address="$HEAD_IP" --port="$PORT" --num-cpus="$CPUS" --num-gpus="$GPUS" \
  --dashboard-host=127.0.0.1 --block &
sleep 5
for node in "${NODES[@]:1}"; do
  srun --nodes=1 --ntasks=1 -w "$node" \
    ray start --address="$ADDRESS" --num-cpus="$CPUS" --num-gpus="$GPUS" --block &
done

# Wait until every node has joined (bounded: a node that cannot start fails the job, never hangs it)
export RAY_ADDRESS="$ADDRESS"
deadline=$((SECONDS + ${ACOT_RAY_JOIN_TIMEOUT_S:-300}))
until [[ "$(python -c 'import ray; ray.init(address="auto", log_to_driver=False); print(sum(n["Alive"] for n in ray.nodes()))' 2> /dev/null)" == "${#NODES[@]}" ]]; do
  if (( SECONDS > deadline )); then
    echo "not all ${#NODES[@]} nodes joined the Ray cluster within ${ACOT_RAY_JOIN_TIMEOUT_S:-300} s" >&2
    exit 1
  fi
  sleep 5
done
echo "all ${#NODES[@]} nodes joined"

cd "$PROJECT"
acot "$@" ray.address=auto

# Ray cluster launcher on GCP: `ray up infra/ray/gcp.yaml` from the project root (see aws.yaml for the flow).
# A CPU head, L4 / A100 GPU workers started on demand; every node mounts one Filestore share at /shared (run
# directories, checkpoints, frame caches, datasets, sweep studies). Fill in: project, region / zone, the
# Filestore IP, the image (a Deep Learning VM image with the NVIDIA driver).
cluster_name: acot
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: gcp
  region: us-central1
  availability_zone: us-central1-a
  project_id: my-gcp-project

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    resources: {CPU: 2}
    node_config:
      machineType: n2-standard-8
      disks:
        - boot: true
          autoDelete: true
          type: PERSISTENT
          initializeParams:
            diskSizeGb: 200
            sourceImage: projects/deeplearning-platform-release/global/images/family/common-cu128-ubuntu-2204-nvidia-570
  gpu_a100:
    min_workers: 0
    max_workers: 4
    resources: {}
    node_config:
      machineType: a2-highgpu-4g           # 4 x A100 40 GiB
      disks:
        - boot: true
          autoDelete: true
          type: PERSISTENT
          initializeParams:
            diskSizeGb: 200
            sourceImage: projects/deeplearning-platform-release/global/images/family/common-cu128-ubuntu-2204-nvidia-570
      scheduling:
        - onHostMaintenance: TERMINATE     # GPU VMs cannot live-migrate
      metadata:
        items:
          - key: install-nvidia-driver
            value: "True"

head_node_type: head

file_mounts:
  ~/acot: .
  ~/.ray/auth_token: ~/.ray/auth_token
rsync_exclude: [".venv", "data", "runs", "sweeps", "metrics", "reports", "mlruns", "mlflow.db", ".dvc/cache", ".git"]

setup_commands:
  - sudo mkdir -p /shared && (mountpoint -q /shared || sudo mount -t nfs -o hard,timeo=600 10.0.0.2:/acot /shared) && sudo chown ubuntu /shared
  - command -v uv || curl -LsSf https://astral.sh/uv/0.13.15/install.sh | sh
  - cd ~/acot && ~/.local/bin/uv sync --frozen --no-dev
  - grep -q "acot/.venv/bin" ~/.bashrc || echo 'export PATH=$HOME/acot/.venv/bin:$PATH RAY_AUTH_MODE=token RAY_ENABLE_UV_RUN_RUNTIME_ENV=0 MLFLOW_TRACKING_URI=http://mlflow.internal:5000' >> ~/.bashrc

head_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379

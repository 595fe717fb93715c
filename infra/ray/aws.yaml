# Ray cluster launcher on AWS: `ray up infra/ray/aws.yaml` from the project root, then
#   acot submit --address http://<head>:8265 -- train benchmark=libero dataset=/shared/data/... output=/shared/runs/...
# (or `ray attach` / `ray dashboard`). A CPU head that runs drivers and the MLflow client, GPU workers that the
# autoscaler starts for training and rollouts. Every node mounts the same EFS file system at /shared: run
# directories, checkpoints, frame caches, datasets and sweep studies must be on storage every node sees.
# Fill in: region / subnet / security group, the EFS id (setup_commands), the AMI (a Deep Learning AMI with the
# NVIDIA driver). Token authentication: `ray get-auth-token --generate` once, then ship it with file_mounts.
cluster_name: acot
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # the head schedules nothing heavy: drivers (acot train / sweep / rollout) take no training slot
    resources: {CPU: 2}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: ami-0123456789abcdef0      # a Deep Learning Base AMI (Ubuntu 22.04) of your region
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
  gpu_a10g:
    min_workers: 0
    max_workers: 8
    resources: {}                          # detected: CPU and GPU of the instance type
    node_config:
      InstanceType: g5.12xlarge            # 4 x A10G 24 GiB: the `full` preset with FSDP2
      ImageId: ami-0123456789abcdef0
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
      InstanceMarketOptions:
        MarketType: spot                   # training resumes from its checkpoints when a spot node goes

head_node_type: head

# The project (code, configs, uv.lock) onto every node; the data stays on /shared
file_mounts:
  ~/acot: .
  ~/.ray/auth_token: ~/.ray/auth_token
rsync_exclude: [".venv", "data", "runs", "sweeps", "metrics", "reports", "mlruns", "mlflow.db", ".dvc/cache", ".git"]
file_mounts_sync_continuously: false

setup_commands:
  # shared storage: the EFS file system every node mounts at /shared
  - sudo mkdir -p /shared && (mountpoint -q /shared || sudo mount -t nfs4 -o nfsvers=4.1,hard,timeo=600 fs-0123456789abcdef0.efs.us-west-2.amazonaws.com:/ /shared) && sudo chown ubuntu /shared
  # the locked environment, built the same way on every node
  - command -v uv || curl -LsSf https://astral.sh/uv/0.13.15/install.sh | sh
  - cd ~/acot && ~/.local/bin/uv sync --frozen --no-dev
  - grep -q "acot/.venv/bin" ~/.bashrc || echo 'export PATH=$HOME/acot/.venv/bin:$PATH RAY_AUTH_MODE=token RAY_ENABLE_UV_RUN_RUNTIME_ENV=0 MLFLOW_TRACKING_URI=http://mlflow.internal:5000' >> ~/.bashrc

head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --head --port=6379 --dashboard-host=0.0.0.0 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
